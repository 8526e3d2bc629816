"""Differentiable skin colour in Dr.Jit: chromophores -> observed reflectance -> linear sRGB.

The adding-doubling model (:mod:`decaysim.optics.skin_optics`) is numpy with matrix inverses
and a data-dependent number of doublings, which Dr.Jit cannot trace; porting it would mean
hand-unrolled 16 x 16 matrix algebra in kernels. It is not needed: with the structure of one
base :class:`~decaysim.optics.skin_optics.SkinState` fixed (thicknesses, scattering, anisotropy,
carotene, pheomelanin ratio, water, no vessel packaging), the layers differ only in their
absorption, so per wavelength the reflectance is a function of two numbers, the epidermal and
the dermal ``mu_a`` [1/cm]. :class:`SkinColourModel` tabulates that function with
:func:`~decaysim.optics.skin_optics.layered_rt` on a per-wavelength grid in ``log mu_a`` spanning
the chromophore bounds, and looks it up by bicubic (Catmull-Rom) interpolation in Dr.Jit
(``dr.gather`` is differentiable; bilinear lookups gave AD gradients 4 % off the model's).
The absorption itself is evaluated exactly: the epidermal ``mu_a`` is affine in the
melanosome fraction, the dermal one multilinear in (blood fraction, oxygen saturation,
methaemoglobin fraction, bilirubin) (Jacques 2013; :func:`~decaysim.optics.skin_optics.
skin_layers`), so both are interpolated from ``skin_layers`` at the corners of the bounds,
without a second copy of the chromophore formulas. The colour is the reflectance integrated
under D65 with the CIE 1931 CMFs and converted to linear sRGB, the linear map of
:func:`~decaysim.optics.appearance.skin.spectrum_to_rgb`.

Everything runs on ``drjit.llvm.ad`` arrays laid out as (pixel, wavelength) flattened, the
wavelength sum a ``dr.block_sum``.
"""

from __future__ import annotations

import itertools

import numpy as np

from decaysim.core.backend import drjit
from decaysim.optics.appearance.skin import spectrum_to_rgb
from decaysim.optics.skin_fit import CHROMOPHORES, SMOOTH_SPECULAR
from decaysim.optics.skin_optics import (
    SKIN_PARAMETERS,
    TISSUE_INDEX,
    Layer,
    SkinState,
    layered_rt,
    skin_layers,
)

AD_NM = (380.0, 780.0, 10.0)  # wavelength grid of the differentiable model [nm]
EPIDERMIS_NODES = 28  # log mu_a nodes of the epidermal table axis [1]
DERMIS_NODES = 40  # log mu_a nodes of the dermal table axis [1]
TABLE_MARGIN = 0.02  # decades added at both ends of each table axis [1]
DERMAL = ("blood_fraction", "oxygen_saturation", "methaemoglobin_fraction", "bilirubin")


def _types():
    dr = drjit()
    from drjit.llvm.ad import Float, UInt32

    return dr, Float, UInt32


class SkinColourModel:
    """Linear sRGB [1] of skin under D65 as a differentiable Dr.Jit function of the chromophores
    :data:`~decaysim.optics.skin_fit.CHROMOPHORES` (module docstring).

    Args:
        base: the fixed skin structure (scalar fields; ``vessel_radius`` must be 0); its values
            of the chromophores are ignored.
        specular: neutral reflectance [1] added to the subsurface reflectance, as in
            :func:`~decaysim.optics.skin_fit.observed_reflectance`.
    """

    def __init__(self, base: SkinState | None = None, *, specular: float = SMOOTH_SPECULAR):
        base = SkinState() if base is None else base
        if base.shape != () or float(base.vessel_radius) != 0.0:
            raise ValueError("the differentiable model needs a scalar base with vessel_radius 0")
        self.wavelengths = np.arange(AD_NM[0], AD_NM[1] + 1e-9, AD_NM[2])
        wl = self.wavelengths
        self.bounds = {n: np.array(CHROMOPHORES[n][2:]) for n in CHROMOPHORES}
        top = 1.0 - float(base.sulfhaemoglobin_fraction)  # met + sulf <= 1
        met = self.bounds["methaemoglobin_fraction"]
        met[1] = min(met[1], top)

        def state(**fields):
            return SkinState(**{**{n: getattr(base, n) for n in SKIN_PARAMETERS}, **fields})

        lo, hi = self.bounds["melanosome_fraction"]
        e_lo, e_hi = (skin_layers(state(melanosome_fraction=v), wl)[0].mu_a for v in (lo, hi))
        self.epidermis = np.stack([e_lo, e_hi])  # (2, W): mu_a at the lower/upper bound
        corners = list(itertools.product((0, 1), repeat=len(DERMAL)))
        self.dermis = np.stack(  # (16, W): dermal mu_a at the corners of the bounds
            [
                skin_layers(state(**{n: self.bounds[n][c] for n, c in zip(DERMAL, corner)}), wl)[
                    1
                ].mu_a
                for corner in corners
            ]
        )
        self.corners = np.array(corners)
        log_e = np.log10(self.epidermis)
        log_d = np.log10(self.dermis)
        self.log_e = (log_e.min(0) - TABLE_MARGIN, log_e.max(0) + TABLE_MARGIN)  # (W,) each
        self.log_d = (log_d.min(0) - TABLE_MARGIN, log_d.max(0) + TABLE_MARGIN)
        t = np.linspace(0.0, 1.0, EPIDERMIS_NODES)[:, None, None]
        u = np.linspace(0.0, 1.0, DERMIS_NODES)[None, :, None]
        mu_e = 10.0 ** (self.log_e[0] + t * (self.log_e[1] - self.log_e[0]))  # (E, 1, W)
        mu_d = 10.0 ** (self.log_d[0] + u * (self.log_d[1] - self.log_d[0]))  # (1, D, W)
        epidermis, dermis = skin_layers(base, wl)
        layers = [
            Layer(mu_e, epidermis.mu_s, epidermis.g, epidermis.thickness),
            Layer(mu_d, dermis.mu_s, dermis.g, dermis.thickness),
        ]
        total = layered_rt(layers, n_tissue=TISSUE_INDEX).r_collimated  # (E, D, W)
        self.table = np.moveaxis(total - SMOOTH_SPECULAR + specular, -1, 0)  # (W, E, D)
        self.kernel = spectrum_to_rgb(np.eye(wl.size), wl)  # (W, 3): linear in the spectrum

    def rgb(self, params: dict):
        """Linear sRGB [1] of N states: ``params`` maps every name of
        :data:`~decaysim.optics.skin_fit.CHROMOPHORES` to a Dr.Jit ``Float`` of size N (values
        within :attr:`bounds`; outside, the table is clamped at its edges). Returns three
        ``Float`` of size N (R, G, B), differentiable with respect to ``params``."""
        dr, Float, UInt32 = _types()
        n = dr.width(params["melanosome_fraction"])
        count = self.wavelengths.size
        index = dr.arange(UInt32, n * count)
        pixel, k = index // count, index % count

        def per_element(name):
            lo, hi = self.bounds[name]
            return (dr.gather(Float, params[name], pixel) - lo) / (hi - lo)

        def spectrum(values):  # (W,) numpy -> per-element Float
            return dr.gather(Float, Float(np.ascontiguousarray(values, np.float32)), k)

        melanin = per_element("melanosome_fraction")
        mu_e = spectrum(self.epidermis[0]) + melanin * spectrum(
            self.epidermis[1] - self.epidermis[0]
        )
        x = [per_element(name) for name in DERMAL]
        mu_d = Float(0.0)
        for corner, values in zip(self.corners, self.dermis):
            weight = Float(1.0)
            for xi, c in zip(x, corner):
                weight = weight * (xi if c else 1.0 - xi)
            mu_d = mu_d + weight * spectrum(values)
        reflectance = self._lookup(dr, Float, UInt32, k, mu_e, mu_d)
        return [dr.block_sum(reflectance * spectrum(self.kernel[:, c]), count) for c in range(3)]

    def _lookup(self, dr, Float, UInt32, k, mu_e, mu_d):
        """Bicubic (Catmull-Rom, C1) table lookup in (log10 mu_a,e, log10 mu_a,d) at each
        element's wavelength ``k``; indices are clamped at the table edges."""
        table = Float(np.ascontiguousarray(self.table, np.float32).ravel())

        def taps(mu, bounds, nodes):
            """Clamped node indices and Catmull-Rom weights of the 4 taps along one axis."""
            lo = dr.gather(Float, Float(bounds[0].astype(np.float32)), k)
            hi = dr.gather(Float, Float(bounds[1].astype(np.float32)), k)
            s = dr.clip((dr.log(mu) / np.log(10.0) - lo) / (hi - lo) * (nodes - 1), 0, nodes - 1)
            i = dr.minimum(UInt32(dr.floor(dr.detach(s))), nodes - 2)
            t = s - Float(i)
            t2, t3 = t * t, t * t * t
            weights = (
                0.5 * (-t3 + 2 * t2 - t),
                0.5 * (3 * t3 - 5 * t2 + 2),
                0.5 * (-3 * t3 + 4 * t2 + t),
                0.5 * (t3 - t2),
            )
            index = [UInt32(dr.clip(Float(i) + offset, 0, nodes - 1)) for offset in (-1, 0, 1, 2)]
            return index, weights

        rows, row_weights = taps(mu_e, self.log_e, EPIDERMIS_NODES)
        cols, col_weights = taps(mu_d, self.log_d, DERMIS_NODES)
        base = k * (EPIDERMIS_NODES * DERMIS_NODES)
        value = Float(0.0)
        for i, wi in zip(rows, row_weights):
            for j, wj in zip(cols, col_weights):
                value = value + wi * wj * dr.gather(Float, table, base + i * DERMIS_NODES + j)
        return value


MAP_ITERATIONS = 40  # Levenberg-Marquardt iterations of :func:`fit_colours` [1]
STOP_GAIN = 1e-7  # relative cost decrease below which a pixel's fit has converged [1]
CHUNK_PIXELS = 16384  # pixels per Dr.Jit evaluation (x 41 wavelengths x 16 taps) [1]


def colour_and_jacobian(model: SkinColourModel, theta: np.ndarray):
    """Linear sRGB (N, 3) and its Jacobian (N, 3, P) with respect to the chromophores of
    ``theta`` (N, P) (columns in the order of :data:`~decaysim.optics.skin_fit.CHROMOPHORES`),
    by reverse-mode AD through :meth:`SkinColourModel.rgb`: the pixels are independent, so one
    backward pass per channel gives every pixel's row of the Jacobian. Evaluated in chunks of
    :data:`CHUNK_PIXELS` pixels (memory bound)."""
    dr, Float, _ = _types()
    names = list(CHROMOPHORES)
    rgb, jacobian = np.empty((len(theta), 3)), np.empty((len(theta), 3, len(names)))
    for start in range(0, len(theta), CHUNK_PIXELS):
        chunk = np.s_[start : start + CHUNK_PIXELS]
        for c in range(3):
            params = {
                n: Float(np.ascontiguousarray(theta[chunk, k], np.float32))
                for k, n in enumerate(names)
            }
            dr.enable_grad(*params.values())
            out = model.rgb(params)
            if c == 0:
                rgb[chunk] = np.stack([np.array(dr.detach(v), np.float64) for v in out], axis=-1)
            dr.backward(out[c])
            jacobian[chunk, c] = np.stack([np.array(dr.grad(params[n])) for n in names], -1)
    return rgb, jacobian


def fit_colours(
    model: SkinColourModel, rgb: np.ndarray, sigma: np.ndarray, *, free=tuple(CHROMOPHORES)
) -> dict:
    """Per-pixel maximum a posteriori chromophores of N measured colours.

    ``rgb`` (N, 3) [linear sRGB], ``sigma`` (N, 3) or (3,) their standard uncertainty. Cost per
    pixel: the whitened colour residual ``(model - rgb)/sigma`` plus the Gaussian priors of
    :data:`~decaysim.optics.skin_fit.CHROMOPHORES`, minimised over the chromophores ``free``
    (default all five; the others stay at their prior means) within their bounds by
    Levenberg-Marquardt (damped Gauss-Newton, one damping per pixel, steps projected onto the
    bounds) with the AD Jacobians of :func:`colour_and_jacobian`, rather than plain gradient
    descent: each pixel's system is tiny (three channels plus priors, at most five unknowns), so
    second-order steps are cheap, and their normal matrix is also the Laplace covariance of the
    uncertainty maps.

    Returns ``estimate`` and ``sd`` (N, P) (P = 5, order of ``CHROMOPHORES``; sd 0 for the
    fixed ones), ``model_rgb`` (N, 3) and ``cost`` (N,) (sum of squared whitened residuals).
    """
    prior = np.array([v[:2] for v in CHROMOPHORES.values()])
    lower, upper = (np.array([model.bounds[n][i] for n in CHROMOPHORES]) for i in (0, 1))
    sigma = np.broadcast_to(np.asarray(sigma, float), rgb.shape)
    unknown = [name for name in free if name not in CHROMOPHORES]
    if unknown or not free:
        raise ValueError(f"free chromophores {unknown or []} not among {list(CHROMOPHORES)}")
    columns = np.array([name in free for name in CHROMOPHORES])
    n, p = len(rgb), int(columns.sum())
    theta = np.broadcast_to(np.clip(prior[:, 0], lower, upper), (n, len(prior))).copy()
    damping = np.full(n, 1e-2)

    def residuals(theta, rows):
        model_rgb, jacobian = colour_and_jacobian(model, theta)
        std = prior[columns, 1]
        r = np.concatenate(
            [(model_rgb - rgb[rows]) / sigma[rows], (theta[:, columns] - prior[columns, 0]) / std],
            1,
        )
        j = np.concatenate(
            [
                jacobian[..., columns] / sigma[rows, :, None],
                np.broadcast_to(np.diag(1 / std), (len(theta), p, p)),
            ],
            1,
        )
        return r, j, model_rgb

    r, j, model_rgb = residuals(theta, np.arange(n))
    cost = np.sum(r**2, axis=1)
    active = np.ones(n, bool)  # pixels still improving
    for _ in range(MAP_ITERATIONS):
        rows = np.flatnonzero(active)
        if rows.size == 0:
            break
        normal = np.einsum("nri,nrj->nij", j[rows], j[rows])
        gradient = np.einsum("nri,nr->ni", j[rows], r[rows])
        scaled = normal + damping[rows, None, None] * normal * np.eye(p)
        trial = theta[rows].copy()
        trial[:, columns] -= np.linalg.solve(scaled, gradient[..., None])[..., 0]
        trial = np.clip(trial, lower, upper)
        r_new, j_new, rgb_new = residuals(trial, rows)
        cost_new = np.sum(r_new**2, axis=1)
        better = cost_new < cost[rows]
        # converged: an accepted step that gains less than STOP_GAIN of the cost, or a
        # damping so large that no step is taken any more
        gain = (cost[rows] - cost_new) / np.maximum(cost[rows], 1e-30)
        kept = rows[better]
        theta[kept], cost[kept], model_rgb[kept] = trial[better], cost_new[better], rgb_new[better]
        r[kept], j[kept] = r_new[better], j_new[better]
        damping[rows] = np.where(better, damping[rows] / 3, damping[rows] * 4)
        active[rows[(better & (gain < STOP_GAIN)) | (damping[rows] > 1e8)]] = False
    sd = np.zeros_like(theta)
    sd[:, columns] = np.sqrt(np.diagonal(np.linalg.pinv(np.einsum("nri,nrj->nij", j, j)), 0, 1, 2))
    return {
        "estimate": theta,
        "sd": sd,
        "model_rgb": model_rgb,
        "cost": cost,
    }
