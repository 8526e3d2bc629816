"""Appearance: the one mapping from simulated fields to optical inputs.

Every consumer (the renderer's textures and medium grids, the exporters' colours, the
validation's colours) gets its optical inputs here, so a field means the same colour everywhere:

* :mod:`.skin`: chromophore state of the two-layer skin from the node fields
  (:class:`SkinAppearance`), adding-doubling albedo, sRGB textures.
* :mod:`.livor`: texel-resolution livor textures (vessel texture, pressure mask, F17 5.15).
* :mod:`.weathering`: material atlas channels -> weathered colour, deposit coverage, wetness
  and relief normal maps (F17 4.4), read by the ``weathered`` BSDF.
* :mod:`.medium`: tet-node fields -> chromophore grids of the volumetric dermis
  (:class:`~decaysim.optics.appearance.medium.MediumGrid`).
* :mod:`.base_colour`: base colours of the exports (false colour of one field texture, or a
  linear albedo sRGB-encoded).
"""
