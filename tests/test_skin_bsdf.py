"""Skin BSDF plugin: sampling vs eval, analytic diffuse albedo, reciprocity, spectral/RGB paths."""

import importlib

import colour
import numpy as np
import pytest

from decaysim.analysis.colorchecker import render_plates
from decaysim.core.backend import mitsuba
from decaysim.optics.appearance import skin as skin_appearance
from decaysim.optics.colour import linear_srgb_to_lab
from decaysim.optics.skin_optics import SkinState, fresnel
from decaysim.render.scene import albedo_texture

mi = mitsuba("llvm_ad_rgb")
import drjit as dr  # noqa: E402  (after the backend configured libLLVM)

from decaysim.mitsuba_plugins import skin_bsdf  # noqa: E402

STATE = SkinState(blood_fraction=0.03, melanosome_fraction=0.04)


def load(albedo, alpha=0.3, eta=1.4):
    return mi.load_dict({"type": "skin", "albedo": albedo, "alpha": alpha, "eta": eta})


def interaction(wi):
    si = dr.zeros(mi.SurfaceInteraction3f)
    si.wi = mi.Vector3f(*wi)
    return si


def hemisphere_grid(n=600):
    """Midpoint grid over the upper hemisphere: directions and solid-angle weights [sr]."""
    t = (np.arange(n) + 0.5) * (np.pi / 2) / n
    p = (np.arange(2 * n) + 0.5) * (2 * np.pi) / (2 * n)
    tt, pp = np.meshgrid(t, p, indexing="ij")
    dirs = np.stack([np.sin(tt) * np.cos(pp), np.sin(tt) * np.sin(pp), np.cos(tt)], -1)
    dirs = dirs.reshape(-1, 3)
    return dirs, (np.sin(tt) * (np.pi / 2 / n) * (np.pi / n)).ravel()


def directional_albedo(bsdf, wi):
    """Integral of eval (cosine included) over the hemisphere [-], per RGB channel."""
    dirs, weights = hemisphere_grid()
    value = bsdf.eval(mi.BSDFContext(), interaction(wi), mi.Vector3f(*dirs.T))
    return np.array(value) @ weights


WI = (0.0, 0.6, 0.8)


def test_sampling_weights_match_integrated_eval():
    bsdf = load(albedo_texture(STATE), alpha=0.4)
    rng = np.random.default_rng(0)
    n = 400_000
    _, w = bsdf.sample(
        mi.BSDFContext(),
        interaction(WI),
        mi.Float(rng.random(n)),
        mi.Point2f(rng.random(n), rng.random(n)),
    )
    w = np.array(w)
    estimate, sigma = w.mean(axis=1), w.std(axis=1) / np.sqrt(n)
    np.testing.assert_allclose(estimate, directional_albedo(bsdf, WI), atol=4 * sigma.max() + 1e-3)


def test_diffuse_part_has_the_analytic_albedo():
    a = 0.4
    with_base = directional_albedo(load({"type": "rgb", "value": [a, a, a]}, alpha=0.5), WI)
    coat_only = directional_albedo(load({"type": "rgb", "value": [0.0, 0.0, 0.0]}, alpha=0.5), WI)
    expected = a * (1 - fresnel(WI[2], 1.0, 1.4))
    np.testing.assert_allclose(with_base - coat_only, expected, rtol=2e-3)


def test_base_albedo_reproduces_the_model_at_normal_incidence():
    """The plugin lit from straight above, integrated over the hemisphere, re-emits the
    adding-doubling model's subsurface reflectance when its texture is the base albedo."""
    wl = np.array([450.0, 560.0, 650.0])
    a = skin_appearance.base_albedo(STATE, wl)
    assert np.all((a > 0) & (a < 1))
    up = (0.0, 0.0, 1.0)
    coat = directional_albedo(load({"type": "rgb", "value": [0.0, 0.0, 0.0]}, alpha=0.5), up)[0]

    def diffuse(value):
        return (
            directional_albedo(load({"type": "rgb", "value": [value] * 3}, alpha=0.5), up)[0] - coat
        )

    model = skin_appearance.subsurface_albedo(STATE, wl)
    rendered = np.array([diffuse(v) for v in a])
    np.testing.assert_allclose(rendered, model, rtol=2e-3)
    # The control: the model's reflectance used directly as the texture is 1/(1 - F(1)) too dark.
    plain = np.array([diffuse(v) for v in model])
    assert np.all(np.abs(plain - model) > 5 * 2e-3 * model)


@pytest.mark.parametrize("alpha", [0.01, 0.1, 0.3, 0.6, 1.0])
@pytest.mark.parametrize("eta", [1.3, 1.4, 1.55, 1.7])
def test_white_furnace_energy_at_most_one(alpha, eta):
    """Albedo 1: the sampled directional albedo (mean sample weight) never exceeds 1."""
    bsdf = load({"type": "rgb", "value": [1.0, 1.0, 1.0]}, alpha=alpha, eta=eta)
    mu = np.array([1.0, 0.95, 0.8, 0.6, 0.4, 0.2, 0.05, 0.01])
    n = 50_000
    rng = np.random.default_rng(7)
    wi = np.repeat(np.stack([np.sqrt(1 - mu**2), np.zeros_like(mu), mu]), n, axis=1)
    _, w = bsdf.sample(
        mi.BSDFContext(),
        interaction(wi),
        mi.Float(rng.random(wi.shape[1])),
        mi.Point2f(rng.random(wi.shape[1]), rng.random(wi.shape[1])),
    )
    w = np.array(w)[0].reshape(mu.size, n)
    energy, sigma = w.mean(axis=1), w.std(axis=1) / np.sqrt(n)
    assert np.all(w >= 0)
    assert np.all(energy <= 1 + 4 * sigma), (energy, sigma)
    # A lossless coat over a white base reflects almost everything at normal incidence.
    assert energy[0] > 0.95


def test_reciprocity():
    bsdf = load(albedo_texture(STATE), alpha=0.35)
    rng = np.random.default_rng(3)
    a = rng.normal(size=(64, 3))
    b = rng.normal(size=(64, 3))
    a[:, 2], b[:, 2] = np.abs(a[:, 2]), np.abs(b[:, 2])
    a /= np.linalg.norm(a, axis=1)[:, None]
    b /= np.linalg.norm(b, axis=1)[:, None]
    ctx = mi.BSDFContext()
    f_ab = np.array(bsdf.eval(ctx, interaction(a.T), mi.Vector3f(*b.T))) / b[:, 2]
    f_ba = np.array(bsdf.eval(ctx, interaction(b.T), mi.Vector3f(*a.T))) / a[:, 2]
    np.testing.assert_allclose(f_ab, f_ba, rtol=1e-4)


@pytest.mark.parametrize("alpha, theta_deg", [(0.05, 10.0), (0.3, 45.0), (0.7, 75.0)])
def test_chi2_sampling_matches_pdf(alpha, theta_deg):
    from mitsuba.chi2 import BSDFAdapter, ChiSquareTest, SphericalDomain

    theta = np.radians(theta_deg)
    wi = [float(np.sin(theta)), 0.0, float(np.cos(theta))]
    sample, pdf = BSDFAdapter(
        "skin",
        {"type": "skin", "alpha": alpha, "eta": 1.45, "albedo": albedo_texture(STATE)},
        wi=wi,
    )
    chi2 = ChiSquareTest(
        domain=SphericalDomain(),
        sample_func=sample,
        pdf_func=pdf,
        sample_dim=3,
        sample_count=400_000,
    )
    assert chi2.run(), chi2.messages


def test_traverse_updates_roughness():
    bsdf = load(albedo_texture(STATE), alpha=0.1)
    wo = mi.Vector3f(0.0, -0.6, 0.8)  # mirror direction: the specular peak
    before = np.array(bsdf.eval(mi.BSDFContext(), interaction(WI), wo))
    params = mi.traverse(bsdf)
    params["alpha"] = 0.6
    params.update()
    after = np.array(bsdf.eval(mi.BSDFContext(), interaction(WI), wo))
    assert np.all(after < before)


def test_rgb_matches_colour_science_for_colorchecker():
    sd = colour.SDS_COLOURCHECKERS["ColorChecker N Ohta"]["dark skin"]
    wl = np.arange(380.0, 781.0, 5.0)
    values = sd.copy().align(colour.SpectralShape(380, 780, 5)).values
    d65 = colour.SDS_ILLUMINANTS["D65"]
    cmfs = colour.MSDS_CMFS["CIE 1931 2 Degree Standard Observer"]
    xyz = colour.sd_to_XYZ(sd, cmfs, d65) / 100
    ref = colour.XYZ_to_RGB(
        xyz,
        "sRGB",
        illuminant=colour.CCS_ILLUMINANTS["CIE 1931 2 Degree Standard Observer"]["D65"],
        chromatic_adaptation_transform=None,
    )
    np.testing.assert_allclose(skin_appearance.spectrum_to_rgb(values, wl), ref, atol=3e-3)


@pytest.fixture
def spectral_variant():
    previous = mi.variant()
    mitsuba("llvm_ad_spectral")
    module = importlib.reload(skin_bsdf)
    yield module
    mitsuba(previous)
    importlib.reload(skin_bsdf)


def test_spectral_variant_uses_the_model_spectrum(spectral_variant):
    wl = np.array([452.5, 541.0, 577.0, 650.0])
    si = interaction((0.0, 0.0, 1.0))
    si.wavelengths = mi.Spectrum(*map(float, wl))
    wo = mi.Vector3f(0.3, 0.0, float(np.sqrt(1 - 0.09)))
    full = np.array(load(albedo_texture(STATE), alpha=0.5).eval(mi.BSDFContext(), si, wo))

    def flat(value):  # regular spectra must carry some mass: use two constant albedos
        texture = {
            "type": "regular",
            "wavelength_min": 380,
            "wavelength_max": 780,
            "values": f"{value}, {value}",
        }
        return np.array(load(texture, alpha=0.5).eval(mi.BSDFContext(), si, wo))

    low, high = flat(0.2), flat(0.8)
    albedo = 0.2 + 0.6 * (full - low) / (high - low)  # eval is affine in the albedo
    grid = np.arange(380.0, 781.0, 5.0)
    expected = np.interp(wl, grid, skin_appearance.base_albedo(STATE, grid))
    np.testing.assert_allclose(albedo.ravel(), expected, rtol=1e-4)


def test_rgb_and_spectral_renders_of_a_patch_agree(spectral_variant):
    """The same skin patch under D65 in llvm_ad_spectral and llvm_ad_rgb: <= 2 dE00 apart."""
    states = [
        STATE,
        SkinState(blood_fraction=0.12, oxygen_saturation=0.2),
        SkinState(melanosome_fraction=0.3, water_fraction=0.2, methaemoglobin_fraction=0.4),
    ]

    def render():
        return render_plates(
            [
                {"type": "skin", "alpha": 0.3, "eta": 1.45, "albedo": albedo_texture(s)}
                for s in states
            ],
            spp=64,
        )

    spectral = render()
    mitsuba("llvm_ad_rgb")
    rgb = render()
    de = colour.delta_E(linear_srgb_to_lab(spectral), linear_srgb_to_lab(rgb), method="CIE 2000")
    assert np.all(de <= 2.0), de


def test_renders_a_sphere():
    scene = mi.load_dict(
        {
            "type": "scene",
            "integrator": {"type": "path", "max_depth": 4},
            "sensor": {
                "type": "perspective",
                "fov": 30,
                "to_world": mi.ScalarTransform4f().look_at(
                    origin=[0, 0, 5], target=[0, 0, 0], up=[0, 1, 0]
                ),
                "film": {"type": "hdrfilm", "width": 24, "height": 24},
                "sampler": {"type": "independent", "sample_count": 8},
            },
            "sphere": {"type": "sphere", "bsdf": {"type": "skin", "albedo": albedo_texture(STATE)}},
            "light": {"type": "constant"},
        }
    )
    image = np.array(mi.render(scene))
    centre = image[8:16, 8:16].reshape(-1, 3).mean(axis=0)
    assert np.all(np.isfinite(image))
    assert centre[0] > centre[1] > centre[2] > 0  # skin reflects red most, blue least
