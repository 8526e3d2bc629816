"""Named body regions (``render.labels``): parts from the arm's bones, sides from gravity, and
the label pass that resolves them on a render."""

import numpy as np
import pytest

from decaysim.geometry.surface import vertex_normals
from decaysim.render.labels import (
    DEPENDENT_COS,
    face_parts,
    face_region,
    region_mask,
    region_names,
)

DOWN = (0.0, 0.0, -9.81)


def face_normals(body):
    faces = body.skin.faces
    normals = vertex_normals(body.skin.vertices, faces)[faces].sum(axis=1)
    return normals / np.linalg.norm(normals, axis=1, keepdims=True)


def test_arm_parts_follow_the_bones_from_elbow_to_fingertips(arm_body):
    """The arm runs along +x from the elbow (assets.arm): the forearm, hand and finger faces
    must follow each other along x, and every face belongs to exactly one part."""
    names, index = face_parts(arm_body, "arm", seed=0)
    assert names == ["forearm", "hand", "fingers"]
    x = arm_body.skin.vertices[arm_body.skin.faces].mean(axis=1)[:, 0]
    medians = [np.median(x[index == k]) for k in range(3)]
    assert medians[0] < 0.262 < medians[1] < medians[2]  # 0.262 m: the wrist of assets.arm
    assert np.all(x[index == 0] < 0.30) and np.all(x[index == 2] > 0.27)
    whole = face_region(arm_body, "body", asset="arm")
    parts = [face_region(arm_body, name, asset="arm") for name in names]
    assert whole.all() and np.array_equal(np.sum(parts, axis=0), np.ones(len(whole)))


def test_dependent_side_faces_gravity_and_swaps_when_gravity_turns(arm_body):
    dependent = face_region(arm_body, "dependent forearm", asset="arm", gravity=DOWN)
    upper = face_region(arm_body, "upper forearm", asset="arm", gravity=DOWN)
    forearm = face_region(arm_body, "forearm", asset="arm")
    z = face_normals(arm_body)[:, 2]
    assert dependent.sum() > 100 and upper.sum() > 100 and not np.any(dependent & upper)
    assert np.all(z[dependent] <= -DEPENDENT_COS + 1e-9) and np.all(forearm[dependent])
    assert np.all(z[upper] >= DEPENDENT_COS - 1e-9)
    flipped = face_region(arm_body, "dependent forearm", asset="arm", gravity=(0, 0, 9.81))
    assert np.array_equal(flipped, upper)


def test_bad_region_names_list_the_allowed_ones(arm_body):
    with pytest.raises(ValueError, match="'elbow'.*allowed: 'body', 'forearm'"):
        face_region(arm_body, "elbow", asset="arm")
    with pytest.raises(ValueError, match="needs a non-zero gravity"):
        face_region(arm_body, "dependent forearm", asset="arm", gravity=None)
    with pytest.raises(ValueError, match="allowed: 'body', 'dependent', 'upper'"):
        face_region(arm_body, "forearm", asset=None)  # user meshes: no parts
    assert "dependent fingers" in region_names("arm") and "jaw" in region_names("head")


def test_label_pass_shows_a_side_only_to_a_camera_that_faces_it(arm_body):
    """From below the dependent faces fill hundreds of pixels and the upper ones none; from
    above it is the other way round (faces turned more than 60 degrees from a camera within
    15 degrees of the axis are back-facing); the region lies within the skin's pixels, whose
    count is the same whatever the faces' labels."""
    dependent = face_region(arm_body, "dependent", asset="arm", gravity=DOWN)
    upper = face_region(arm_body, "upper", asset="arm", gravity=DOWN)
    everything = np.ones(len(dependent), bool)
    size = (120, 90)
    below = {
        k: region_mask(arm_body, f, resolution=size, view=(0, 0, -1))
        for k, f in (("dependent", dependent), ("upper", upper), ("all", everything))
    }
    above = region_mask(arm_body, dependent, resolution=size, view=(0, 0, 1))
    assert below["dependent"].shape == (90, 120)
    assert below["dependent"].sum() > 500 and below["upper"].sum() == 0 and above.sum() == 0
    assert np.all(below["all"][below["dependent"]])
    assert region_mask(arm_body, upper, resolution=size, view=(0, 0, 1)).sum() > 500
