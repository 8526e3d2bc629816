"""Procedural embedded assets (an arm with 22 bones, a head with skull and mandible, a hydrant
prop), each a UV-mapped skin surface over bone surfaces, ready for tetrahedralisation.
:mod:`.build` holds the presets and :func:`build_asset`; :mod:`.arm`, :mod:`.head` and
:mod:`.prop` define the shapes as signed distance functions (:mod:`decaysim.geometry.sdf`),
:mod:`.parts` the bone part they return."""

from decaysim.assets.build import ASSET_NAMES, PRESETS, LayeredAsset, build_asset

__all__ = ["ASSET_NAMES", "PRESETS", "LayeredAsset", "build_asset"]
