"""Optics: reference spectra (:mod:`.spectra`), the spectral two-layer skin model solved by
adding-doubling (:mod:`.skin_optics`), its fit to measured reflectance (:mod:`.skin_fit`),
colour maths (:mod:`.colour`) and the one mapping from simulated fields to optical inputs
(:mod:`.appearance`)."""
