"""Livor textures at texel resolution (F17 5.15): the vessel texture and the pressure mask act
per texel, between the tet nodes that carry the blood.

The livor solver holds the blood per tet node; the skin colour needs it per texel. The node
values divided by the capacity that the texture resolves (``c m (1 - mask)``) are interpolated
and multiplied by the vessel texture ``m`` and, for the mobile part only (fixed blood does not
blanch), by ``1 - mask`` of each texel. At a vertex this is (h + f)/c.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage


def texel_positions(body, resolution: int) -> np.ndarray:
    """Rest skin position of each texel [m], shape (R, R, 3) (0 outside the charts)."""
    return body.texture_operator(resolution).apply(body.skin.vertices)


def _mask_at(mask: np.ndarray | None, resolution: int) -> np.ndarray:
    """The pressure mask [1] resampled to shape (R, R) (zeros without a mask)."""
    if mask is None:
        return np.zeros((resolution, resolution))
    if mask.shape[0] == resolution:
        return mask
    return np.clip(
        ndimage.zoom(mask, resolution / mask.shape[0], order=1, grid_mode=True, mode="nearest"),
        0.0,
        1.0,
    )


def _texel_vessel(livor, resolution: int) -> np.ndarray:
    """The vessel texture [1] of ``livor`` at the rest texel positions, shape (R, R) (1 outside
    the charts); static, so computed once per solver, texture and resolution (its Perlin noise
    took a quarter of an output step's CPU time on the thesis arm)."""
    cache = livor.__dict__.setdefault("_texel_vessel", {})
    texture, m = cache.get(resolution, (None, None))
    if texture is not livor.vessel_texture:
        op = livor.body.texture_operator(resolution)
        pos = texel_positions(livor.body, resolution)
        m = np.where(
            op.padded, livor.vessel_texture(pos.reshape(-1, 3)).reshape(resolution, resolution), 1.0
        )
        m.flags.writeable = False
        cache[resolution] = (livor.vessel_texture, m)
    return m


def livor_textures(livor, state, resolution: int) -> dict[str, np.ndarray]:
    """UV textures [1], shape (R, R), of a :class:`~decaysim.solvers.livor.LivorSolver` state:
    haemoglobin saturation (F17 5.15), oxygen saturation and the fixed share of the blood.

    ``livor`` supplies the static model (capacity, vessel texture) and its current conditions
    (the pressure mask); ``state`` the blood fields.
    """
    livor.update()
    livor.set_time(state.time)
    body = livor.body
    op = body.texture_operator(resolution)
    to_skin = body.node_to_skin
    mobile, fixed = livor.texel_blood(state)
    m = np.ones((resolution, resolution))
    if livor.vessel_texture is not None:
        m = _texel_vessel(livor, resolution)
        m = m + (1.0 - m) * livor.distension(state.time)  # capillaries distend (physical model)
    free = 1.0 - _mask_at(livor.pressure_mask, resolution)
    saturation = m * (free * op.apply(to_skin @ mobile) + op.apply(to_skin @ fixed))
    fields = {name: to_skin @ value for name, value in livor.diagnostics(state).items()}
    return {
        "haemoglobin_saturation": np.clip(saturation, 0.0, 1.0),
        "oxygen_saturation": op.apply(fields["oxygen_saturation"]),
        "fixed_fraction": op.apply(fields["fixed_fraction"]),
    }


def solver_textures(solver, state, resolution: int) -> dict[str, np.ndarray]:
    """The texel-resolution textures [1] that a solver's fields need beyond plain interpolation
    of its node fields (livor: F17 5.15); empty for the other solvers."""
    from decaysim.solvers.livor import LivorSolver

    if isinstance(solver, LivorSolver):
        return livor_textures(solver, state, resolution)
    return {}
