"""OpenPose joint maps (the SMPLify-X tables, the SMPL+H / SMPL maps derived from them) and
real OpenPose output."""

from __future__ import annotations

import json
import pathlib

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


REAL = pathlib.Path(__file__).resolve().parent / "data" / "real_openpose"


def test_real_openpose_output_is_read_whole():
    # Two real photos with the detections OpenPose wrote (tests/data/real_openpose/README.md):
    # 1 + 4 persons; person 1 of im1857 has 14 face points with tiny negative confidences.
    from jsmplx._openpose_io import read_keypoints, smplifyx_targets

    raw = json.loads((REAL / "keypoints" / "im1857_keypoints.json").read_text())
    conf = np.asarray(raw["people"][1]["face_keypoints_2d"]).reshape(70, 3)[:, 2]
    assert (conf < 0).sum() == 14 and conf.min() > -1e-3  # what OpenPose wrote
    counts = {}
    for stem, n in (("im1097", 1), ("im1857", 4)):
        fk = read_keypoints(REAL / "keypoints" / f"{stem}_keypoints.json")
        assert len(fk.people) == n and not fk.errors
        counts[stem] = fk.repairs["negative_confidence"]
        for p in fk.people:
            t = smplifyx_targets(p)
            assert np.isfinite(t).all() and (t[:, 2] >= 0).all()
            assert (t[:25, 2] > 0).sum() >= 8  # enough body points to fit every person
    assert counts == {"im1097": 0, "im1857": 14}
    p1 = read_keypoints(REAL / "keypoints" / "im1857_keypoints.json").people[1]
    np.testing.assert_array_equal(p1.face[conf < 0, 2], 0.0)
    np.testing.assert_array_equal(p1.face[conf >= 0, 2], conf[conf >= 0].astype(np.float32))
