"""OpenPose joint maps: the SMPLify-X tables, and the SMPL+H / SMPL maps derived from them."""

from __future__ import annotations

import numpy as np

from jsmplx import JOINT_NAMES, VERTEX_JOINT_NAMES, openpose


def _names(kind):
    if kind == "smplx":
        return list(JOINT_NAMES) + list(VERTEX_JOINT_NAMES)
    if kind == "smplh":
        return list(JOINT_NAMES[:22]) + list(JOINT_NAMES[25:]) + list(VERTEX_JOINT_NAMES)
    return list(JOINT_NAMES[:22]) + ["left_hand", "right_hand"] + list(VERTEX_JOINT_NAMES)


def test_smplx_map_is_the_reference_table():
    m = openpose.model_joint_map("smplx", use_face_contour=True)
    assert m.shape == (135,)
    assert list(m[:25]) == [55, 12, 17, 19, 21, 16, 18, 20, 0, 2, 5, 8, 1, 4, 7, 56, 57, 58, 59,
                            60, 61, 62, 63, 64, 65]
    assert list(m[67:118]) == list(range(76, 127)) and list(m[118:]) == list(range(127, 144))
    assert openpose.model_joint_map("smplx").shape == (118,)


def test_maps_name_the_same_joints_in_every_layout():
    ref = _names("smplx")
    mx = openpose.model_joint_map("smplx")
    for kind in ("smplh", "smpl"):
        names = _names(kind)
        m = openpose.model_joint_map(kind)
        for t in range(118):
            if m[t] >= 0:
                assert names[m[t]] == ref[mx[t]], (kind, t)
    # SMPL+H matches every body and hand target; SMPL every body target
    assert (openpose.model_joint_map("smplh")[:67] >= 0).all()
    assert (openpose.model_joint_map("smpl")[:25] >= 0).all()
    # the published SMPL+H left-hand row (smplify-x) as a spot check
    assert list(openpose.model_joint_map("smplh")[25:30]) == [20, 34, 35, 36, 63]


def test_hand_maps_follow_openpose_finger_order():
    names = _names("smplx")
    lh = [names[i] for i in openpose.model_joint_map("smplx")[25:46]]
    assert lh[0] == "left_wrist"
    # OpenPose hand: thumb 1-4, index 5-8, middle 9-12, ring 13-16, pinky 17-20 (tips last)
    assert lh[1:5] == ["left_thumb1", "left_thumb2", "left_thumb3", "lthumb"]
    assert lh[17:21] == ["left_pinky1", "left_pinky2", "left_pinky3", "lpinky"]


def test_keypoints_to_targets_order():
    body = np.arange(75.0).reshape(25, 3)
    lh = np.full((21, 3), 1.0)
    rh = np.full((21, 3), 2.0)
    face = np.arange(210.0).reshape(70, 3)
    t = openpose.keypoints_to_targets(body, lh, rh, face, use_face_contour=True)
    assert t.shape == (135, 3)
    np.testing.assert_array_equal(t[67:118], face[17:68])
    np.testing.assert_array_equal(t[118:], face[:17])
    assert set(openpose.zero_weight_targets()) == {1, 9, 12}
