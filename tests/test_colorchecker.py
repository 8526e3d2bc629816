"""ColorChecker through the spectral render pipeline vs colour-science's reference Lab (issue 4)."""

import numpy as np

from decaysim.analysis.colorchecker import reference_lab, validate_colorchecker
from decaysim.core.backend import mitsuba
from decaysim.optics.colour import linear_srgb_to_lab


def test_colorchecker_within_targets_and_variant_restored():
    mi = mitsuba("llvm_ad_rgb")
    result = validate_colorchecker()
    assert mi.variant() == "llvm_ad_rgb"
    assert len(result["patches"]) == 24
    assert result["mean_de00"] <= 0.5
    assert result["max_de00"] <= 1.5


def test_lab_conversion_of_white_and_grey():
    lab = linear_srgb_to_lab([[1.0, 1.0, 1.0], [0.18, 0.18, 0.18]])
    # sRGB's white point is D65 to the 4 decimals of its xy: a*, b* ~ 0.01.
    np.testing.assert_allclose(lab[0], [100.0, 0.0, 0.0], atol=0.02)
    np.testing.assert_allclose(lab[1, 1:], 0.0, atol=0.02)  # neutral stays neutral


def test_reference_is_the_classic_checker():
    names, lab = reference_lab()
    assert names[0] == "dark skin" and names[-1].startswith("black")
    assert lab[18, 0] > 90 and lab[23, 0] < 25  # white and black patches
    assert lab[14, 1] > 40  # "red" patch has a strongly positive a*
