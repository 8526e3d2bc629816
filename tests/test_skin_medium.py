"""Chromophore medium: weights reproduce the model's dermal absorption; grid sampling of tet fields."""

import numpy as np

from decaysim.backend import mitsuba
from decaysim.skin_optics import SkinState, skin_layers

mi = mitsuba("llvm_ad_rgb")  # the module's helpers need a variant; the medium itself is spectral
from decaysim.mitsuba_plugins import skin_medium  # noqa: E402


def test_chromophore_weights_reproduce_dermal_absorption():
    rng = np.random.default_rng(2)
    n = 30
    met = rng.uniform(0, 0.5, n)
    state = SkinState(blood_fraction=rng.uniform(0, 0.3, n), oxygen_saturation=rng.uniform(0, 1, n),
                      methaemoglobin_fraction=met, sulfhaemoglobin_fraction=rng.uniform(0, 0.5, n),
                      water_fraction=rng.uniform(0.05, 0.9, n), bilirubin=rng.uniform(0, 200, n))
    wl = np.linspace(380.0, 780.0, 41)
    weights = skin_medium.chromophore_weights(state)
    mu_a = sum(w[:, None] * skin_medium.CHROMOPHORES[k](wl) for k, w in weights.items())
    np.testing.assert_allclose(mu_a, skin_layers(state, wl)[1].mu_a, rtol=1e-12)


def test_node_field_sampling_is_exact_for_linear_fields(blob_body):
    nodes = blob_body.tet_nodes
    field = 2.0 + nodes @ np.array([30.0, -10.0, 5.0])  # linear: barycentric interpolation is exact
    grid, lo, hi = skin_medium.sample_node_field(blob_body, field, (12, 8, 8))
    nz, ny, nx = grid.shape
    centres = [lo[a] + (np.arange(n) + 0.5) * (hi[a] - lo[a]) / n
               for a, n in zip((2, 1, 0), (nz, ny, nx))]
    zz, yy, xx = np.meshgrid(*centres, indexing="ij")
    expected = 2.0 + 30.0 * xx - 10.0 * yy + 5.0 * zz
    inside = ((xx / 0.05) ** 2 + (yy / 0.05) ** 2 + (zz / 0.15) ** 2) < 0.8  # well inside the blob
    assert inside.sum() > 50
    np.testing.assert_allclose(grid[inside], expected[inside], rtol=1e-9)
    outside = ((xx / 0.05) ** 2 + (yy / 0.05) ** 2 + (zz / 0.15) ** 2) > 1.2
    assert np.all(grid[outside] == 0.0)
