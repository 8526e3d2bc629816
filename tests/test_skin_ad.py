"""The differentiable Dr.Jit skin colour model against the adding-doubling model it tabulates:
colours, AD gradients against finite differences, and per-pixel fits."""

import numpy as np
import pytest

from decaysim.optics.appearance.skin import spectrum_to_rgb
from decaysim.optics.colour import delta_e00, linear_srgb_to_lab
from decaysim.optics.skin_ad import SkinColourModel, colour_and_jacobian, fit_colours
from decaysim.optics.skin_fit import CHROMOPHORES, colour_grid, observed_reflectance
from decaysim.optics.skin_optics import SkinState

THREE = ("melanosome_fraction", "blood_fraction", "oxygen_saturation")


@pytest.fixture(scope="module")
def model():
    return SkinColourModel()


def exact_rgb(theta):
    """Linear sRGB of (N, 5) chromophore vectors through the adding-doubling model."""
    wl = colour_grid()
    state = SkinState(**{n: theta[:, k] for k, n in enumerate(CHROMOPHORES)})
    return spectrum_to_rgb(observed_reflectance(state, wl), wl)


def random_states(n, seed):
    rng = np.random.default_rng(seed)
    return np.column_stack(
        [
            rng.uniform(0.005, 0.3, n),  # melanosome fraction
            rng.uniform(0.005, 0.3, n),  # blood fraction
            rng.uniform(0.0, 1.0, n),  # oxygen saturation
            rng.uniform(0.0, 0.6, n),  # methaemoglobin fraction
            rng.uniform(0.0, 400.0, n),  # bilirubin [umol/L]
        ]
    )


def test_table_colour_matches_adding_doubling(model):
    theta = random_states(60, 1)
    rgb, _ = colour_and_jacobian(model, theta)
    de = delta_e00(linear_srgb_to_lab(rgb), linear_srgb_to_lab(exact_rgb(theta)))
    assert de.max() < 0.3, de.max()


def test_ad_gradient_matches_finite_differences_of_the_adding_doubling_model(model):
    theta = np.array([[0.04, 0.05, 0.6, 0.1, 50.0], [0.15, 0.12, 0.3, 0.3, 200.0]])
    _, jacobian = colour_and_jacobian(model, theta)
    for k, name in enumerate(CHROMOPHORES):
        low, high = CHROMOPHORES[name][2:]
        h = 1e-3 * (high - low)
        up, down = theta.copy(), theta.copy()
        up[:, k] += h
        down[:, k] -= h
        fd = (exact_rgb(up) - exact_rgb(down)) / (2 * h)  # (N, 3)
        error = np.abs(jacobian[:, :, k] - fd).max() / np.abs(fd).max()
        assert error < 1e-2, (name, error)


def test_per_pixel_fit_recovers_three_chromophores_from_noisy_colours(model):
    theta = np.array(
        [[0.02, 0.03, 0.7, 0, 10], [0.08, 0.06, 0.4, 0, 10], [0.15, 0.12, 0.5, 0, 10]], float
    )
    rgb = exact_rgb(np.repeat(theta, 50, axis=0))
    noisy = rgb * np.random.default_rng(5).normal(1, 0.003, rgb.shape)
    fit = fit_colours(model, noisy, 0.003 * noisy, free=THREE)
    estimate = fit["estimate"].reshape(3, 50, 5)
    for k in range(3):
        median = np.median(estimate[:, :, k], axis=1)
        np.testing.assert_allclose(median, theta[:, k], rtol=0.1, err_msg=THREE[k])
        assert np.all(fit["sd"][:, k] > 0)
    assert np.all(fit["sd"][:, 3:] == 0) and np.all(estimate[:, :, 3:] == theta[:, None, 3:])
    de = delta_e00(linear_srgb_to_lab(fit["model_rgb"]), linear_srgb_to_lab(noisy))
    assert np.median(de) < 0.1


def test_five_free_chromophores_keep_their_priors_where_colour_cannot_tell(model):
    theta = random_states(20, 2)
    rgb = exact_rgb(theta)
    fit = fit_colours(model, rgb, 0.003 * rgb)
    de = delta_e00(linear_srgb_to_lab(fit["model_rgb"]), linear_srgb_to_lab(rgb))
    assert np.median(de) < 0.2  # the colours are reproduced ...
    prior_sd = np.array([v[1] for v in CHROMOPHORES.values()])
    # ... but bilirubin is barely constrained by three channels: its posterior sd stays close
    # to the prior's, while melanin's shrinks well below it
    assert np.median(fit["sd"][:, 4]) > 0.5 * prior_sd[4]
    assert np.median(fit["sd"][:, 0]) < 0.1 * prior_sd[0]
    lower = np.array([v[2] for v in CHROMOPHORES.values()])
    upper = np.array([v[3] for v in CHROMOPHORES.values()])
    assert np.all((fit["estimate"] >= lower) & (fit["estimate"] <= upper))
