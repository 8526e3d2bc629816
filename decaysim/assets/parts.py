"""The bone part of what an asset builder (:mod:`.arm`, :mod:`.head`, :mod:`.prop`) returns."""

from __future__ import annotations

from dataclasses import dataclass

from decaysim.geometry.sdf import Sdf


@dataclass
class Bone:
    """A named bone shape, before :func:`~decaysim.assets.build.build_asset` clips it to the
    flesh.

    Attributes:
        name: bone and mesh name, e.g. "ulna".
        sdf: signed distance to the bone shape [m], negative inside.
    """

    name: str
    sdf: Sdf
