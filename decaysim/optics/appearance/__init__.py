"""Appearance: the one mapping from simulated fields to optical inputs.

Every consumer (the renderer's textures and medium grids, the exporters' colours, the
validation's colours) gets its optical inputs here, so a field means the same colour everywhere:

* :mod:`.skin`: chromophore state of the two-layer skin from the node fields
  (:class:`SkinAppearance`), adding-doubling albedo, sRGB textures.
* :mod:`.livor`: texel-resolution livor textures (vessel texture, pressure mask, F17 5.15).
"""
