"""Recording material deposits in the atlas: depositing squares, seam-safe footprints, splatting.

F17 4.3 (after Guenther et al. 2012 for the one-texel baseline):

* 4.3.1 (eqs. 4.7-4.10): a square of world-space edge length ``d`` (the particle size [m]) is laid
  into the tangent plane of the hit triangle at the hit point ``x``, spanned by a triangle edge
  ``e`` and ``v = n x e``.
* 4.3.2: the square is split over the charts it meets, so that no part crosses a UV seam: its
  footprint is every chart texel whose world point lies in the square's box (|a|, |b|, |h| <=
  d/2 in the frame of the hit triangle) and whose triangle faces it, on whichever chart.
  Texels near the square come from a uniform spatial hash of the texel centres (F17 3.3.1 hashes
  triangles; over texels the work per deposit does not grow with the mesh resolution).
* 4.3.3 (eqs. 4.11-4.13): each texel gets the splat texture's value at its square coordinates
  (the scalar projections 4.11-4.12).

The geometry runs as Dr.Jit kernels, one lane per event
(:mod:`decaysim.solvers.weathering.square_kernel`).

Deviation: eq. 4.13 writes the same density ``S * dm`` into every covered texel; here the deposit
is normalised so that its world-space integral ``sum(m_t * A_t)`` equals the amount the particle
gives up, exactly (material is conserved to rounding, whatever the texel density or the seams).
Pick-up removes the fraction ``c * S`` of the material in each texel of the same footprint.

Everything is vectorised over a whole wavefront of deposit events; there is no per-event loop.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from decaysim.core.atlas import MaterialAtlas
from decaysim.geometry.raster import rasterize_uv
from decaysim.geometry.surface import SurfaceMesh
from decaysim.solvers.weathering.square_kernel import SquareRasteriser

SPLAT_SIZE = 64
"""Side of the splat textures [texels]; loaded images are resampled to it."""
BUILTIN_SPLATS = ("square", "round", "blurred", "splash")
DEPOSIT_MODES = ("square", "texel")


# --------------------------------------------------------------------------------------------
# splat textures (F17 4.3.3, Fig. 14)


def builtin_splat(name: str, size: int = SPLAT_SIZE) -> np.ndarray:
    """(size, size) greyscale stencil in [0, 1]: "square", "round", "blurred" or "splash"."""
    t = (np.arange(size) + 0.5) / size - 0.5
    x, y = np.meshgrid(t, t)
    r = np.hypot(x, y)
    if name == "square":
        return np.ones((size, size))
    if name == "round":
        return (r <= 0.5).astype(float)
    if name == "blurred":
        return np.where(r <= 0.5, np.exp(-0.5 * (r / 0.2) ** 2), 0.0)
    if name == "splash":
        rng = np.random.default_rng(7)
        theta = np.arctan2(y, x)
        edge = 0.26 + sum(
            a * np.cos(k * theta + p)
            for a, k, p in zip(
                rng.uniform(0.02, 0.06, 4), (3, 5, 7, 11), rng.uniform(0, 2 * np.pi, 4)
            )
        )
        out = (r <= edge).astype(float)
        for c, s in zip(rng.uniform(-0.38, 0.38, (7, 2)), rng.uniform(0.02, 0.05, 7)):
            out = np.maximum(out, (np.hypot(x - c[0], y - c[1]) <= s).astype(float))
        return out
    raise ValueError(
        f"unknown splat {name!r}; built in: {', '.join(BUILTIN_SPLATS)} "
        "(or give the path of a greyscale image)"
    )


def load_splat(name_or_path: str | os.PathLike, size: int = SPLAT_SIZE) -> np.ndarray:
    """A built-in splat by name, or any greyscale (or RGB, averaged) image file resampled to
    size^2."""
    name = os.fspath(name_or_path)
    if name in BUILTIN_SPLATS:
        return builtin_splat(name, size)
    if not os.path.exists(name):
        raise ValueError(
            f"splat {name!r} is neither built in ({', '.join(BUILTIN_SPLATS)}) nor a file"
        )
    from decaysim.core.backend import mitsuba

    mi = mitsuba()
    bitmap = mi.Bitmap(name).convert(
        mi.Bitmap.PixelFormat.Y, mi.Struct.Type.Float32, srgb_gamma=False
    )
    image = np.asarray(bitmap, dtype=np.float64).reshape(bitmap.height(), bitmap.width())
    t = (np.arange(size) + 0.5) / size
    return np.clip(
        _bilinear(
            image[None], np.zeros(size * size, np.int64), *(a.ravel() for a in np.meshgrid(t, t))
        ).reshape(size, size),
        0.0,
        1.0,
    )


def _bilinear(stack: np.ndarray, which: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Bilinear lookup in images ``stack[which]`` at (u, v) in [0, 1] (v down, row 0 at v = 0)."""
    h, w = stack.shape[1:]
    x = np.clip(u * w - 0.5, 0.0, w - 1.0)
    y = np.clip(v * h - 0.5, 0.0, h - 1.0)
    x0 = np.minimum(x.astype(np.int64), w - 2 if w > 1 else 0)
    y0 = np.minimum(y.astype(np.int64), h - 2 if h > 1 else 0)
    fx, fy = x - x0, y - y0
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    return (stack[which, y0, x0] * (1 - fx) + stack[which, y0, x1] * fx) * (1 - fy) + (
        stack[which, y1, x0] * (1 - fx) + stack[which, y1, x1] * fx
    ) * fy


@dataclass
class Footprint:
    """Texels touched by a batch of deposit events.

    Attributes:
        event: (n,) event index of each (event, texel) pair.
        texel: (n,) flat atlas texel.
        weight: (n,) splat value S in (0, 1] at the texel (eq. 4.13; texels where it is 0 are
            left out).
        norm: (k,) per event sum of S * texel area [m^2]: the deposit's world-space footprint.
    """

    event: np.ndarray
    texel: np.ndarray
    weight: np.ndarray
    norm: np.ndarray


class Depositor:
    """Turns surface hits into atlas footprints and moves material between particles and atlas.

    Args:
        surface: the UV-mapped surface [m] (simulation vertices and faces as traced).
        atlas: the material atlas over ``surface``.
        mode: "square" (depositing squares, F17 4.3) or "texel" (one texel per deposit, Guenther
            et al. 2012, the baseline).
        splats: splat names or image paths; events refer to them by index.
        max_size: largest depositing square expected [m] (sets the spatial hash cell).
    """

    def __init__(
        self,
        surface: SurfaceMesh,
        atlas: MaterialAtlas,
        mode: str = "square",
        splats=("round",),
        max_size: float = 0.01,
    ):
        if mode not in DEPOSIT_MODES:
            raise ValueError(f"deposit mode {mode!r}; allowed: {', '.join(DEPOSIT_MODES)}")
        self.surface, self.atlas, self.mode = surface, atlas, mode
        self.splats = np.stack([load_splat(s) for s in splats])
        self.uv_tri = surface.uvs[surface.uv_faces]
        self.max_size = float(max_size)
        texel, face, bary = rasterize_uv(surface.uvs, surface.uv_faces, atlas.resolution)
        self.rasteriser = SquareRasteriser(texel, face, bary, self.splats)
        area = atlas.texel_area.ravel()[texel]
        #: texel grid cell [m]: half the largest square, at least two texels
        self.cell = max(0.5 * self.max_size, 2.0 * float(np.sqrt(np.median(area))))
        self.set_vertices(surface.vertices)

    def set_vertices(self, vertices: np.ndarray) -> None:
        """Lay squares out on the surface with ``vertices`` (n, 3) [m] (e.g. the deformed skin)."""
        f = self.surface.faces
        self.tri = vertices[f]
        edge = self.tri[:, 1] - self.tri[:, 0]
        cross = np.cross(edge, self.tri[:, 2] - self.tri[:, 0])
        self.normal = cross / np.maximum(np.linalg.norm(cross, axis=1, keepdims=True), 1e-300)
        self.edge = edge / np.maximum(np.linalg.norm(edge, axis=1, keepdims=True), 1e-300)
        self.rasteriser.set_geometry(self.tri, self.normal, self.edge, self.cell)

    def footprint(
        self, x: np.ndarray, face: np.ndarray, bary: np.ndarray, size: np.ndarray, splat: np.ndarray
    ) -> Footprint:
        """Atlas texels and splat weights of deposit events at ``x`` (k, 3) [m] on ``face``.

        ``bary`` (k, 3) are the barycentrics of ``x`` on its face, ``size`` (k,) the square edge
        [m], ``splat`` (k,) indices into the splat list. Events whose square covers no texel
        centre (squares smaller than a texel) fall back to the one texel holding ``x``.
        """
        atlas = self.atlas
        k = len(x)
        area = atlas.texel_area.ravel()
        hit_texel = atlas.texel_at(np.einsum("kc,kcd->kd", bary, self.uv_tri[face]))
        if self.mode == "texel" or k == 0:
            return Footprint(np.arange(k), hit_texel, np.ones(k), area[hit_texel])
        ev, texel, weight = self.rasteriser.pairs(x, face, size, splat)
        norm = np.bincount(ev, weight * area[texel], minlength=k).astype(np.float64)  # int if empty
        empty = np.flatnonzero(norm <= 0)
        if len(empty):
            keep = norm[ev] > 0
            ev = np.concatenate([ev[keep], empty])
            texel = np.concatenate([texel[keep], hit_texel[empty]])
            weight = np.concatenate([weight[keep], np.ones(len(empty))])
            norm[empty] = area[hit_texel[empty]]
        return Footprint(ev, texel, weight, norm)

    # ---------------------------------------------------------------- material transfer (F17 4.2.2)
    def exchange(self, fp: Footprint, deposit: np.ndarray, pickup: np.ndarray) -> np.ndarray:
        """Deposit ``deposit`` (k, C) [kg] and pick up fractions ``pickup`` (k, C) [1] over ``fp``.

        Pick-up reads the atlas before this batch's deposits: each event takes ``c * S`` of each
        texel's material (scaled down where overlapping events together ask for more than all of
        it). Deposits add ``amount * S / norm`` [kg/m^2] per texel. Returns the picked-up amounts
        (k, C) [kg]. Atlas world totals change by exactly ``deposit.sum(0) - picked.sum(0)``.
        """
        atlas = self.atlas
        RR = atlas.resolution**2
        flat = atlas.flat
        area = atlas.texel_area.ravel()[fp.texel]
        k, C = deposit.shape
        picked = np.zeros((k, C))
        for c in np.flatnonzero((pickup > 0).any(0)):
            ask = pickup[fp.event, c] * fp.weight
            total = np.bincount(fp.texel, ask, minlength=RR)[fp.texel]
            take = ask / np.maximum(total, 1.0) * flat[c, fp.texel]
            picked[:, c] = np.bincount(fp.event, take * area, minlength=k)
            flat[c] -= np.bincount(fp.texel, take, minlength=RR)
            np.maximum(flat[c], 0.0, out=flat[c])
        share = fp.weight / fp.norm[fp.event]
        for c in np.flatnonzero((deposit > 0).any(0)):
            flat[c] += np.bincount(fp.texel, deposit[fp.event, c] * share, minlength=RR)
        return picked
