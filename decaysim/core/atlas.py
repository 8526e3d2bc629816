"""Material atlas: named material channels stored as surface densities in a UV texture
(F17 4.2, 4.3).

Each texel of a ``resolution`` x ``resolution`` texture over the surface's UV layout holds, per
channel, an amount of material per unit world area [kg/m^2] (any consistent mass unit works).
Image row 0 is the top of the texture (``v = 1``), as in
:class:`decaysim.core.body.TextureOperator`. A texel belongs to the single UV triangle that contains
its centre (``texel_face``); texels in the gutters between charts belong to no face and never hold
material, so the world-space integral ``sum(m * texel_area)`` of a channel is exactly the amount on
the surface.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from decaysim.geometry.raster import rasterize_uv
from decaysim.geometry.surface import SurfaceMesh


@dataclass
class MaterialAtlas:
    """Per-texel material densities over a UV-mapped surface.

    Attributes:
        channels: channel names, e.g. ("metal", "rust", "water", "moss").
        resolution: texture width = height [texels].
        data: (n_channels, resolution, resolution) material density [kg/m^2].
        texel_face: (resolution, resolution) face whose UV triangle holds the texel centre, -1 else.
        texel_area: (resolution, resolution) world area of the texel [m^2], 0 outside the charts.
        texel_position: (resolution, resolution, 3) world position of the texel centre [m].
        nearest_covered: (resolution^2,) flat index of the closest texel inside a chart.
    """

    channels: tuple[str, ...]
    resolution: int
    data: np.ndarray
    texel_face: np.ndarray
    texel_area: np.ndarray
    texel_position: np.ndarray
    nearest_covered: np.ndarray

    @classmethod
    def for_surface(cls, surface: SurfaceMesh, channels, resolution: int) -> MaterialAtlas:
        """An empty atlas over ``surface``'s UV layout (the surface must have UVs)."""
        if not surface.has_uv:
            raise ValueError(f"{surface.name}: the mesh has no UVs; a material atlas needs them")
        channels = tuple(channels)
        if len(set(channels)) != len(channels) or not channels:
            raise ValueError(f"atlas channels must be distinct and non-empty, got {channels}")
        R = int(resolution)
        texel, face, bary = rasterize_uv(surface.uvs, surface.uv_faces, R)
        if len(texel) == 0:
            raise ValueError(f"{surface.name}: no texel centre falls inside a UV triangle at {R}^2")
        texel_face = np.full(R * R, -1, dtype=np.int64)
        texel_face[texel] = face
        world = surface.face_areas()
        uv_tri = surface.uvs[surface.uv_faces]
        e1, e2 = uv_tri[:, 1] - uv_tri[:, 0], uv_tri[:, 2] - uv_tri[:, 0]
        uv_area = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
        area = np.zeros(R * R)
        area[texel] = world[face] / np.maximum(uv_area[face] * R * R, 1e-300)
        position = np.zeros((R * R, 3))
        position[texel] = np.einsum("kc,kcd->kd", bary, surface.vertices[surface.faces[face]])
        covered = (texel_face >= 0).reshape(R, R)
        _, (ii, jj) = ndimage.distance_transform_edt(~covered, return_indices=True)
        return cls(
            channels,
            R,
            np.zeros((len(channels), R, R)),
            texel_face.reshape(R, R),
            area.reshape(R, R),
            position.reshape(R, R, 3),
            (ii * R + jj).ravel(),
        )

    # ---------------------------------------------------------------- channels
    def index(self, name: str) -> int:
        try:
            return self.channels.index(name)
        except ValueError:
            raise ValueError(
                f"unknown atlas channel {name!r}; channels: {', '.join(self.channels)}"
            ) from None

    def __getitem__(self, name: str) -> np.ndarray:
        return self.data[self.index(name)]

    @property
    def flat(self) -> np.ndarray:
        """(n_channels, resolution^2) view of :attr:`data`."""
        return self.data.reshape(len(self.channels), -1)

    def totals(self) -> np.ndarray:
        """(n_channels,) world-space amount of each channel on the surface [kg]."""
        return self.flat @ self.texel_area.ravel()

    def centroid(self, name: str) -> np.ndarray:
        """(3,) amount-weighted world position of a channel [m]."""
        w = self[name].ravel() * self.texel_area.ravel()
        if w.sum() <= 0:
            raise ValueError(f"channel {name!r} is empty")
        return (self.texel_position.reshape(-1, 3) * w[:, None]).sum(0) / w.sum()

    def fill(self, name: str, density: float) -> None:
        """Set a channel to ``density`` [kg/m^2] on every texel inside the charts."""
        self[name][...] = np.where(self.texel_face >= 0, float(density), 0.0)

    # ---------------------------------------------------------------- texel lookup
    def texel_at(self, uv: np.ndarray) -> np.ndarray:
        """(k,) flat texel index containing UV points (k, 2), snapped into the nearest chart
        texel."""
        R = self.resolution
        col = np.clip(np.floor(uv[:, 0] * R), 0, R - 1).astype(np.int64)
        row = np.clip(np.floor((1.0 - uv[:, 1]) * R), 0, R - 1).astype(np.int64)
        return self.nearest_covered[row * R + col]

    def padded(self, image: np.ndarray, padding: int = 4) -> np.ndarray:
        """Copy of a (R, R[, c]) image with gutter texels within ``padding`` filled from the charts.

        Bilinear lookups and mip-maps at chart borders then do not blend in gutter values.
        """
        R = self.resolution
        flat = image.reshape(R * R, -1)
        rows, cols = np.divmod(self.nearest_covered, R)
        distance = np.hypot(rows - np.arange(R * R) // R, cols - np.arange(R * R) % R)
        out = flat.copy()
        near = distance <= padding
        out[near] = flat[self.nearest_covered[near]]
        return out.reshape(image.shape)

    # ---------------------------------------------------------------- state exchange
    def to_dict(self) -> dict[str, np.ndarray]:
        """Channel name -> (R, R) density copy, the layout of ``BodyState.atlas_material``."""
        return {name: self.data[i].copy() for i, name in enumerate(self.channels)}

    def load_dict(self, channels: dict[str, np.ndarray]) -> None:
        """Take channel densities from a dict (missing channels are left as they are)."""
        for name, values in channels.items():
            values = np.asarray(values, dtype=np.float64)
            if values.shape != self.texel_face.shape:
                raise ValueError(
                    f"atlas channel {name!r} has shape {values.shape}, expected "
                    f"{self.texel_face.shape}"
                )
            self[name][...] = values
