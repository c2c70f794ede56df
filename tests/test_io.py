"""Input/output layer: OpenPose parsing, data-folder scanning, batching, atomic writers, config."""

from __future__ import annotations

import json
import os
import pathlib
import pickle
import warnings

import jax
import numpy as np
import pytest
from PIL import Image

import jsmplx
from jsmplx import _write
from jsmplx._config import ConfigError, FitConfig, config_from_dict, load_config
from jsmplx._data import image_size, make_batches, scan_data_folder, select_gender
from jsmplx._openpose_io import (
    KeypointError,
    parse_keypoints,
    read_keypoints,
    smplifyx_targets,
)
from jsmplx.keypoints import MIDHIP_WEIGHT


def _flat(n: int, start: float = 1.0, conf: float = 0.9) -> list[float]:
    out: list[float] = []
    for i in range(n):
        out += [start + i, 100.0 + start + i, conf]
    return out


def _person(**over: object) -> dict[str, object]:
    p: dict[str, object] = {
        "pose_keypoints_2d": _flat(25, 0.0),
        "hand_left_keypoints_2d": _flat(21, 1000.0),
        "hand_right_keypoints_2d": _flat(21, 2000.0),
        "face_keypoints_2d": _flat(70, 3000.0),
    }
    p.update(over)
    return p


def _write_json(path: pathlib.Path, obj: object) -> pathlib.Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj))
    return path


# --------------------------------------------------------------------------- OpenPose parsing


def test_parse_shapes_and_genders() -> None:
    fk = parse_keypoints(
        {
            "people": [
                _person(gender_pd="Male", gender_pd_conf=0.7),
                _person(gender_gt={"gender": "f", "confidence": 0.9}),
            ]
        },
        "x_keypoints.json",
    )
    assert len(fk.people) == 2 and not fk.errors
    p0, p1 = fk.people
    assert p0.body.shape == (25, 3) and p0.lhand.shape == (21, 3) and p0.face.shape == (70, 3)
    assert p0.body.dtype == np.float32
    assert p0.gender_pd == "male" and p0.gender_pd_conf == pytest.approx(0.7)
    assert p1.gender_gt == "female" and p1.gender_gt_conf == pytest.approx(0.9)
    assert select_gender(p0, "neutral", "pd") == "male"
    assert select_gender(p0, "neutral", "gt") == "neutral"
    assert select_gender(p1, "neutral", "none") == "neutral"


def test_missing_hands_and_face_are_zeros() -> None:
    fk = parse_keypoints(
        {
            "people": [
                {
                    "pose_keypoints_2d": _flat(25),
                    "hand_left_keypoints_2d": [],
                    "face_keypoints_2d": None,
                }
            ]
        }
    )
    p = fk.people[0]
    assert not fk.errors
    assert np.all(p.lhand == 0) and np.all(p.rhand == 0) and np.all(p.face == 0)
    assert set(p.missing_parts) == {
        "hand_left_keypoints_2d",
        "hand_right_keypoints_2d",
        "face_keypoints_2d",
    }


@pytest.mark.parametrize(
    "person, kind, text",
    [
        (
            _person(hand_left_keypoints_2d=_flat(20)),
            "length",
            "people[0].hand_left_keypoints_2d has 60 values, expected 63",
        ),
        (_person(pose_keypoints_2d=_flat(17)), "length", "has 51 values, expected 75 or 54"),
        (_person(pose_keypoints_2d=["a"] + _flat(25)[1:]), "format", "non-numeric"),
        ({"hand_left_keypoints_2d": _flat(21)}, "missing", "pose_keypoints_2d is missing"),
        (
            _person(
                pose_keypoints_2d=_flat(25, conf=0.0),
                hand_left_keypoints_2d=_flat(21, conf=0),
                hand_right_keypoints_2d=[],
                face_keypoints_2d=[],
            ),
            "confidence",
            "all keypoint confidences zero",
        ),
        ("not a person", "format", "people[0] is a str"),
    ],
)
def test_person_errors_are_one_line_and_named(person: object, kind: str, text: str) -> None:
    fk = parse_keypoints({"people": [person, _person()]}, "d/keypoints/f_keypoints.json")
    assert len(fk.people) == 1 and fk.people[0].index == 1  # the good person keeps index 1
    (err,) = fk.errors
    assert isinstance(err, KeypointError) and err.kind == kind and err.person == 0
    msg = str(err)
    assert "\n" not in msg and msg.startswith("d/keypoints/f_keypoints.json: ") and text in msg


def test_detector_output_as_it_occurs_is_repaired_not_rejected() -> None:
    # OpenPose writes tiny negative confidences for low-score face points; NaN / inf / null
    # values appear in converted files. Such points become "not detected"; the person is kept.
    face = _flat(70, 3000.0)
    face[2::3] = [-2.6e-5, -1.7e-4] + [0.8] * 68
    body = _flat(25)
    body[3] = float("nan")  # x of keypoint 1
    lhand = _flat(21, 1000.0)
    lhand[4:6] = [float("inf"), 0.5]
    rhand = _flat(21, 2000.0)
    rhand[0] = None  # type: ignore[call-overload]
    fk = parse_keypoints(
        {"people": [_person(face_keypoints_2d=face, pose_keypoints_2d=body,
                            hand_left_keypoints_2d=lhand, hand_right_keypoints_2d=rhand)]},
        "d/f_keypoints.json",
    )  # fmt: skip
    assert not fk.errors and len(fk.people) == 1
    p = fk.people[0]
    assert fk.repairs == {"negative_confidence": 2, "nonfinite": 3}
    assert (p.face[:2, 2] == 0).all() and (p.face[2:, 2] == np.float32(0.8)).all()
    np.testing.assert_array_equal(p.body[1], [0, 0, 0])
    np.testing.assert_array_equal(p.lhand[1], [0, 0, 0])
    np.testing.assert_array_equal(p.rhand[0], [0, 0, 0])
    np.testing.assert_array_equal(p.body[2], np.float32([3.0, 103.0, 0.9]))  # neighbours intact
    assert len(fk.warnings) == 4
    assert all(w.startswith("d/f_keypoints.json: people[0].") for w in fk.warnings)
    assert any("face_keypoints_2d: 2 negative confidences set to 0" in w for w in fk.warnings)
    assert np.isfinite(smplifyx_targets(p)).all()


def _versioned(version: float, **extra: object) -> dict[str, object]:
    """One person as OpenPose ``version`` writes it: before 1.1 the arrays have no ``_2d``."""
    p = _person(**extra)
    if version < 1.1:
        p = {k.replace("_2d", ""): v for k, v in p.items()}
    return {"version": version, "people": [p]}


@pytest.mark.parametrize("version", [1.0, 1.1, 1.2, 1.3, 1.5, 1.7])
def test_every_openpose_json_version(version: float) -> None:
    extra: dict[str, object] = {}
    if version >= 1.3:  # person_id, 3-D and part-candidate arrays (ignored)
        extra = {"person_id": [7], "pose_keypoints_3d": [], "face_keypoints_3d": []}
    data = _versioned(version, **extra)
    if version >= 1.3:
        data["part_candidates"] = [{"0": [1.0, 2.0, 0.5]}]
    fk = parse_keypoints(data)
    assert not fk.errors and fk.keypoint_format == "openpose25"
    ref = parse_keypoints({"people": [_person()]}).people[0]
    p = fk.people[0]
    for part in ("body", "lhand", "rhand", "face"):
        np.testing.assert_array_equal(getattr(p, part), getattr(ref, part))
    assert p.person_id == (7 if version >= 1.3 else None)
    untracked = parse_keypoints({"people": [_person(person_id=[-1])]}).people[0]
    assert untracked.person_id is None


def test_openpose_coco18_body_becomes_body25() -> None:
    # The older OpenPose COCO model: Nose, Neck, RShoulder, RElbow, RWrist, LShoulder, LElbow,
    # LWrist, RHip, RKnee, RAnkle, LHip, LKnee, LAnkle, REye, LEye, REar, LEar (OpenPose docs).
    coco = _flat(18, 10.0)
    coco[8 * 3 + 2] = 0.6  # RHip
    coco[11 * 3 + 2] = 0.7  # LHip
    fk = parse_keypoints({"people": [_person(pose_keypoints_2d=coco)]})
    assert not fk.errors and fk.keypoint_format == "openpose18"
    b = fk.people[0].body
    c = np.asarray(coco, np.float32).reshape(18, 3)
    np.testing.assert_array_equal(b[:8], c[:8])  # nose .. left wrist: same order
    np.testing.assert_array_equal(b[9:12], c[8:11])  # right hip, knee, ankle
    np.testing.assert_array_equal(b[12:15], c[11:14])  # left hip, knee, ankle
    np.testing.assert_array_equal(b[15:19], c[14:18])  # eyes, ears
    np.testing.assert_allclose(b[8, :2], (c[8, :2] + c[11, :2]) / 2)  # MidHip: hips' midpoint
    # the lower hip confidence, times the derived mid-hip's weight (jsmplx.keypoints)
    assert b[8, 2] == pytest.approx(0.6 * MIDHIP_WEIGHT)
    np.testing.assert_array_equal(b[19:], 0.0)  # no feet in COCO-18
    with pytest.raises(KeypointError, match="expected openpose25 or openpose18"):
        parse_keypoints({"people": [_person()]}, "x.json", keypoint_format="coco17")
    forced = parse_keypoints({"people": [_person()]}, "x.json", keypoint_format="openpose18")
    assert "has 75 values, expected 54" in str(forced.errors[0])


def test_file_level_errors(tmp_path: pathlib.Path) -> None:
    good = json.dumps({"people": [_person()]})
    cases = {
        "trunc": (good[: len(good) // 2], "truncated JSON"),
        "malformed": ('{"people": [1,, 2]}', "malformed JSON"),
        "empty": ("", "empty file"),
        "toplevel": ("[1, 2, 3]", "top level is a list"),
        "nopeople": ('{"version": 1.3}', "no 'people' key"),
        "peoplenotlist": ('{"people": {"a": 1}}', "'people' is a dict"),
    }
    for name, (text, expect) in cases.items():
        p = tmp_path / f"{name}_keypoints.json"
        p.write_text(text)
        with pytest.raises(KeypointError) as info:
            read_keypoints(p)
        assert str(info.value).startswith(f"{p}: ") and expect in str(info.value), name
        assert "\n" not in str(info.value)
    (tmp_path / "bin_keypoints.json").write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(KeypointError, match="not UTF-8"):
        read_keypoints(tmp_path / "bin_keypoints.json")
    with pytest.raises(KeypointError, match="file not found"):
        read_keypoints(tmp_path / "nope_keypoints.json")


def test_zero_people_is_not_an_error() -> None:
    fk = parse_keypoints({"version": 1.3, "people": []})
    assert fk.people == () and fk.errors == () and fk.num_entries == 0


def test_targets_order() -> None:
    fk = parse_keypoints({"people": [_person()]})
    p = fk.people[0]
    t = smplifyx_targets(p)
    assert t.shape == (118, 3)
    np.testing.assert_array_equal(t[:25], p.body)
    np.testing.assert_array_equal(t[25:46], p.lhand)
    np.testing.assert_array_equal(t[46:67], p.rhand)
    np.testing.assert_array_equal(t[67:118], p.face[17:68])
    tc = smplifyx_targets(p, use_face_contour=True)
    assert tc.shape == (135, 3)
    np.testing.assert_array_equal(tc[:118], t)
    np.testing.assert_array_equal(tc[118:], p.face[0:17])


# --------------------------------------------------------------------------- data folder


def _image(path: pathlib.Path, w: int, h: int) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.zeros((h, w, 3), np.uint8)).save(path)


def test_image_size_from_header_and_exif(tmp_path: pathlib.Path) -> None:
    _image(tmp_path / "a.png", 64, 48)
    assert image_size(tmp_path / "a.png") == (64, 48)
    img = Image.fromarray(np.zeros((48, 64, 3), np.uint8))
    exif = img.getexif()
    exif[0x0112] = 6  # rotated 90°: OpenCV (and OpenPose) sees a 48 x 64 image
    img.save(tmp_path / "r.jpg", exif=exif)
    assert image_size(tmp_path / "r.jpg") == (48, 64)
    (tmp_path / "bad.png").write_bytes(b"\x89PNG garbage")
    with pytest.raises(ValueError, match="not a readable image"):
        image_size(tmp_path / "bad.png")


def test_scan_rows_failures_and_fallback(tmp_path: pathlib.Path) -> None:
    d = tmp_path / "data"
    _image(d / "images" / "f1.png", 80, 60)
    _image(d / "images" / "f2.JPG", 40, 30)
    _write_json(d / "keypoints" / "f1_keypoints.json", {"people": [_person(), _person()]})
    _write_json(d / "keypoints" / "f2_keypoints.json", {"people": [_person(gender_gt="male")]})
    _write_json(d / "keypoints" / "noimg_keypoints.json", {"people": [_person()]})
    _image(d / "images" / "orphan.png", 10, 10)
    res = scan_data_folder(d, max_persons=1, gender_label="gt")
    assert res.frames == ["f1", "f2", "noimg", "orphan"]
    assert [(r.frame, r.person, r.image_size, r.gender) for r in res.rows] == [
        ("f1", 0, (80, 60), "neutral"),
        ("f2", 0, (40, 30), "male"),
    ]
    assert res.skipped and res.skipped[0]["person"] == 1
    kinds = {f.kind: f for f in res.failures}
    assert set(kinds) == {"missing_image", "missing_keypoints"}
    assert kinds["missing_image"].file.endswith("noimg_keypoints.json")
    assert kinds["missing_keypoints"].file.endswith("orphan.png")
    res2 = scan_data_folder(d, image_size_fallback=(100, 50))
    assert [(r.frame, r.image_size) for r in res2.rows][-1] == ("noimg", (100, 50))
    assert res2.rows[-1].image_path is None


def test_scan_missing_folders(tmp_path: pathlib.Path) -> None:
    res = scan_data_folder(tmp_path / "nope")
    assert [f.kind for f in res.failures] == ["missing_folder"]
    (tmp_path / "d" / "images").mkdir(parents=True)
    res = scan_data_folder(tmp_path / "d")
    assert res.failures[0].kind == "missing_folder" and "keypoints" in res.failures[0].file


def test_batches_fixed_size_padded_by_gender(tmp_path: pathlib.Path) -> None:
    d = tmp_path / "data"
    for i, g in enumerate(["male", "female", "male", "male", "female"]):
        _image(d / "images" / f"f{i}.png", 20, 10)
        _write_json(d / "keypoints" / f"f{i}_keypoints.json", {"people": [_person(gender_pd=g)]})
    rows = scan_data_folder(d, gender_label="pd").rows
    batches = make_batches(rows, 2)
    assert [(b.gender, b.n_valid) for b in batches] == [("male", 2), ("male", 1), ("female", 2)]
    for b in batches:
        assert b.keypoints.shape == (2, 118, 3) and b.image_size.shape == (2, 2)
        assert b.valid.tolist() == [True] * b.n_valid + [False] * (2 - b.n_valid)
        assert np.isfinite(b.keypoints).all()
    padded = batches[1]
    np.testing.assert_array_equal(padded.keypoints[1], padded.keypoints[0])
    assert [r.frame for r in batches[0].rows] == ["f0", "f2"]
    with pytest.raises(ValueError):
        make_batches(rows, 0)


# --------------------------------------------------------------------------- writers


def test_atomic_write_keeps_old_content_on_failure(
    tmp_path: pathlib.Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    target = tmp_path / "sub" / "f.bin"
    _write.atomic_write_bytes(target, b"old")

    def boom(src: str, dst: object) -> None:
        raise KeyboardInterrupt

    monkeypatch.setattr(_write.os, "replace", boom)
    with pytest.raises(KeyboardInterrupt):
        _write.atomic_write_bytes(target, b"new")
    monkeypatch.undo()
    assert target.read_bytes() == b"old"
    assert list(_write.tmp_files(tmp_path)) == []
    assert sorted(os.listdir(target.parent)) == ["f.bin"]


def _plain_types_only(obj: object) -> bool:
    if isinstance(obj, dict):
        return all(isinstance(k, str) and _plain_types_only(v) for k, v in obj.items())
    if isinstance(obj, list):
        return all(_plain_types_only(v) for v in obj)
    if isinstance(obj, np.ndarray):
        return obj.dtype != object
    return isinstance(obj, (str, int, float, bool, type(None)))


def test_person_result_files_and_resume_marker(tmp_path: pathlib.Path) -> None:
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=1)
    d = {
        "betas": np.ones((1, 10), np.float32),
        "loss": [3.0, 2.0],
        "gender": "male",
        "focal_length": np.float64(5000.0),
        "nested": {"a": np.arange(3)},
    }
    overlay = np.zeros((30, 40, 3), np.uint8)
    assert not _write.outputs_exist(tmp_path, "img", 0)
    written = _write.write_person_result(
        tmp_path, "img", 0, d, sphere.vertices, sphere.faces, overlay, overlay
    )
    assert len(written) == 6 and _write.outputs_exist(tmp_path, "img", 0)
    paths = _write.person_paths(tmp_path, "img", 0)
    with open(paths["pkl"], "rb") as fh:
        loaded = pickle.load(fh)
    assert _plain_types_only(loaded) and loaded["gender"] == "male"
    assert isinstance(loaded["focal_length"], float)
    with np.load(paths["npz"], allow_pickle=False) as z:
        assert str(z["gender"]) == "male" and z["loss"].tolist() == [3.0, 2.0]
    mesh = trimesh.load(paths["obj"], process=False, force="mesh")
    assert mesh.vertices.shape == sphere.vertices.shape
    assert trimesh.load(paths["ply"], process=False).faces.shape == sphere.faces.shape
    assert Image.open(paths["overlay"]).size == (40, 30)
    paths["side"].unlink()  # a file listed in the marker is gone → not done any more
    assert not _write.outputs_exist(tmp_path, "img", 0)
    paths["done"].write_text("{broken")
    assert not _write.outputs_exist(tmp_path, "img", 0)
    assert list(_write.tmp_files(tmp_path)) == []


def test_mesh_conventions() -> None:
    rng = np.random.default_rng(0)
    v = rng.normal(size=(5, 3))
    a = 0.3
    rot = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    t = np.array([0.1, -0.2, 4.0])
    cam = _write.mesh_vertices(v, rot, t, "camera")
    np.testing.assert_allclose(cam, (rot @ v.T).T + t)
    np.testing.assert_allclose(_write.mesh_vertices(v, rot, t, "opengl"), cam * [1, -1, -1])
    # smplify-x: trimesh rotation_matrix(radians(180), [1, 0, 0]) on the body-frame vertices.
    import trimesh

    rx = trimesh.transformations.rotation_matrix(np.radians(180), [1, 0, 0])[:3, :3]
    np.testing.assert_allclose(_write.mesh_vertices(v, rot, t, "reference"), v @ rx.T, atol=1e-12)
    with pytest.raises(ValueError):
        _write.mesh_vertices(v, rot, t, "nope")


def test_write_json_nan_and_numpy(tmp_path: pathlib.Path) -> None:
    _write.write_json(
        tmp_path / "s.json", {"a": np.float32(1.5), "b": float("nan"), "c": np.arange(2)}
    )
    assert json.loads((tmp_path / "s.json").read_text()) == {"a": 1.5, "b": None, "c": [0, 1]}


# --------------------------------------------------------------------------- config

# The keys and values of smplify-x's cfg_files/fit_smplx.yaml, including its YAML quirks
# (exponents without sign are strings to PyYAML; jaw weights as "x,y,z" strings).
REFERENCE_YAML = """\
dataset: 'openpose'
joints_to_ign:
    - 1
    - 9
    - 12
data_folder: "data"
output_folder: 'smplx_debug'
prior_folder: 'priors'
model_folder: 'models'
result_folder: 'results'
gender: "neutral"
model_type: 'smplx'
use_cuda: True
float_dtype: "float32"
use_joints_conf: True
use_pca: True
use_hands: True
use_face: True
flat_hand_mean: False
num_gaussians: 8
body_prior_type: 'l2'
left_hand_prior_type: l2
right_hand_prior_type: l2
jaw_prior_type: 'l2'
focal_length: 5000
num_pca_comps: 12
rho: 100
interpenetration: True
df_cone_height: 0.0001
ign_part_pairs: ["9,16", "9,17", "6,16", "6,17", "1,2", "12,22"]
penalize_outside: True
max_collisions: 128
optim_type: 'lbfgsls'
ftol: 1e-9
gtol: 1e-9
lr: 1.0
maxiters: 30
interactive: True
visualize: False
body_pose_prior_weights: [4.04e2, 4.04e2, 57.4e0, 4.78e0, 4.78e0]
coll_loss_weights: [0.0, 0.0, 0.0, 0.01, 1.0]
shape_weights: [1.0e2, 5.0e1, 1.0e1, 0.5e1, 0.5e1]
expr_weights: [1.0e2, 5.0e1, 1.0e1, 0.5e1, 0.5e1]
hand_pose_prior_weights: [4.04e2, 4.04e2, 57.4, 4.78, 4.78]
jaw_pose_prior_weights:
    - 4.04e03,4.04e04,4.04e04
    - 4.04e03,4.04e04,4.04e04
    - 574,5740,5740
    - 47.8,478,478
    - 47.8,478,478
hand_joints_weights: [0.0, 0.0, 0.0, 0.1, 2.0]
face_joints_weights: [0.0, 0.0, 0.0, 0.0, 2.0]
use_vposer: True
vposer_ckpt: "vposer"
"""


def test_reference_yaml_parses_to_the_defaults(tmp_path: pathlib.Path) -> None:
    p = tmp_path / "fit_smplx.yaml"
    p.write_text(REFERENCE_YAML)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the reference file has no unknown keys
        cfg, run = load_config(p)
    default = FitConfig()
    for name in (
        "body_pose_prior_weights",
        "shape_weights",
        "expr_weights",
        "hand_pose_prior_weights",
        "hand_joints_weights",
        "face_joints_weights",
        "coll_loss_weights",
    ):
        np.testing.assert_allclose(getattr(cfg, name), getattr(default, name), err_msg=name)
    np.testing.assert_allclose(cfg.jaw_pose_prior_weights, default.jaw_pose_prior_weights)
    assert cfg.jaw_pose_prior_weights[0] == (4040.0, 40400.0, 40400.0)
    assert cfg.ftol == 1e-9 and isinstance(cfg.ftol, float)
    assert cfg.num_stages == 5 and cfg.focal_length == 5000.0 and cfg.num_pca_comps == 12
    assert cfg.interpenetration is True and cfg.use_face_contour is False
    assert cfg.ign_part_pairs[0] == (9, 16) and cfg.joints_to_ign == [1, 9, 12]
    assert run["data_folder"] == "data" and run["model_folder"] == "models"
    assert run["vposer_ckpt"] == "vposer"


def test_config_unknown_keys_warn_once_and_errors() -> None:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        cfg, _ = config_from_dict({"foo": 1, "bar": 2, "maxiters": "12"}, "x.yaml")
    assert len(caught) == 1 and "bar, foo" in str(caught[0].message)
    assert cfg.maxiters == 12
    with pytest.raises(ConfigError, match="x.yaml: shape_weights has 2 stages"):
        config_from_dict({"shape_weights": [1, 2]}, "x.yaml")
    with pytest.raises(ConfigError, match=r"jaw_pose_prior_weights\[0\] has 2 values"):
        config_from_dict({"jaw_pose_prior_weights": ["1,2"] * 5}, "x.yaml")
    with pytest.raises(ConfigError, match="focal_length must be a number"):
        config_from_dict({"focal_length": "abc"}, "x.yaml")
    with pytest.raises(ConfigError, match="use_pca must be true/false"):
        config_from_dict({"use_pca": "maybe"}, "x.yaml")


def test_config_collision_stage_keys_reach_the_fit_options() -> None:
    """``collision_maxiters`` and ``collision_every`` (the converged collision stages of
    benchmarks/RESULTS.md, "Collision stages run to convergence") set the engine's FitOptions;
    the cap is still bounded by ``maxiters``; zero is refused with the file's name."""
    from jsmplx._engine import make_engine
    from jsmplx._pipeline import EngineOptions

    keys = {"collision_every": "100", "collision_maxiters": 1000, "maxiters": 400,
            "interpenetration": False}  # fmt: skip
    cfg, _ = config_from_dict(keys, "x.yaml")
    assert cfg.collision_every == 100 and cfg.collision_maxiters == 1000
    opts = make_engine(EngineOptions(cfg, "neutral", None, None, 118, 1)).fit_options
    assert (opts.collision_every, opts.collision_iters, opts.max_iters) == (100, 400, 400)
    default = make_engine(EngineOptions(FitConfig(interpenetration=False), "neutral", None,
                                        None, 118, 1)).fit_options  # fmt: skip
    assert (default.collision_every, default.collision_iters) == (30, 60)
    for key in ("collision_every", "collision_maxiters"):
        with pytest.raises(ConfigError, match="x.yaml: collision_maxiters and collision_every"):
            config_from_dict({key: 0}, "x.yaml")


def test_config_precondition_from_reaches_the_fit_options() -> None:
    """``precondition_from`` (1-based stage, 0 off) becomes ``FitOptions.precondition``
    (0-based, None off); a stage past the schedule is refused with the file's name."""
    from jsmplx._engine import make_engine
    from jsmplx._pipeline import EngineOptions

    for value, expect in ((4, 3), (1, 0), (0, None)):
        cfg, _ = config_from_dict({"precondition_from": value, "interpenetration": False})
        opts = make_engine(EngineOptions(cfg, "neutral", None, None, 118, 1)).fit_options
        assert opts.precondition == expect
    assert FitConfig().precondition_from == 0
    with pytest.raises(ConfigError, match=r"x.yaml: precondition_from must be in 0\.\.5"):
        config_from_dict({"precondition_from": 6}, "x.yaml")


@pytest.mark.parametrize("key", ["carry_memory", "pipeline_stages"])
def test_config_solver_switches_reach_the_fit_options(key: str) -> None:
    """``carry_memory`` and ``pipeline_stages`` (on by default) become the ``FitOptions`` fields
    of the same name; a value that is not true/false is refused with the file's name."""
    from jsmplx._engine import make_engine
    from jsmplx._pipeline import EngineOptions

    for value, expect in (("false", False), (True, True)):
        cfg, _ = config_from_dict({key: value, "interpenetration": False})
        opts = make_engine(EngineOptions(cfg, "neutral", None, None, 118, 1)).fit_options
        assert getattr(opts, key) is expect
    assert getattr(FitConfig(), key) and getattr(jsmplx.FitOptions(), key)
    with pytest.raises(ConfigError, match=f"x.yaml: {key} must be true/false"):
        config_from_dict({key: "sometimes"}, "x.yaml")


def test_command_line_engine_fits_the_problem_of_jsmplx_fit() -> None:
    """With the default config, the command line's engine fits what :func:`jsmplx.fit` fits by
    default, on which every accuracy and time in benchmarks/RESULTS.md was measured: the same
    fit options and the same collision set-up (pair capacity, posed vertices, cone, buffers,
    face parts). Until 2026-12-22 the engine kept 2048 pairs per mesh against the API's 256,
    and its fits took 1.5-1.7x as long per person."""
    from jsmplx._engine import make_engine
    from jsmplx._pipeline import EngineOptions

    eng = make_engine(EngineOptions(FitConfig(), "neutral", None, None, 118, 1))
    assert eng.fit_options == jsmplx.FitOptions()
    mine, api = eng.problem.collision, jsmplx.self_collision(eng.model)
    static = ("max_collisions", "max_vertices", "sigma", "penalize_outside", "margin",
              "node_capacity", "max_pairs", "max_candidates")  # fmt: skip
    assert {k: getattr(mine, k) for k in static} == {k: getattr(api, k) for k in static}
    assert mine.max_collisions == jsmplx.backend_choices().collision_capacity
    for k in ("faces", "face_parts", "part_parents", "part_bits"):
        np.testing.assert_array_equal(np.asarray(getattr(mine, k)), np.asarray(getattr(api, k)))
    assert mine.tree is not None and api.tree is not None  # the fixed leaf order of the fit
    for a, b in zip(jax.tree_util.tree_leaves(mine.tree), jax.tree_util.tree_leaves(api.tree),
                    strict=True):  # fmt: skip
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_config_file_errors(tmp_path: pathlib.Path) -> None:
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "none.yaml")
    (tmp_path / "bad.yaml").write_text("a: [1, 2\n")
    with pytest.raises(ConfigError, match="invalid YAML"):
        load_config(tmp_path / "bad.yaml")


def test_ply_writer_matches_trimesh_export(tmp_path: pathlib.Path) -> None:
    """The PLY bytes equal trimesh's binary PLY export of the same mesh once the comment lines
    are removed (header and body), and read back to the same float32 vertices and faces."""
    import trimesh

    rng = np.random.default_rng(4)
    v = rng.normal(size=(57, 3)) * [1.0, 1e-3, 100.0]
    f = np.concatenate([rng.permutation(57), rng.integers(0, 57, size=63)]).reshape(40, 3)

    def without_comments(data: bytes) -> bytes:
        head, body = data.split(b"end_header\n", 1)
        lines = [ln for ln in head.split(b"\n") if not ln.startswith(b"comment")]
        return b"\n".join(lines) + b"end_header\n" + body

    ours = _write.ply_bytes(v, f)
    theirs = trimesh.Trimesh(v, f, process=False).export(file_type="ply")
    assert b"comment jsmplx" in ours and without_comments(ours) == without_comments(theirs)
    _write.write_mesh(tmp_path / "m.ply", v, f)
    back = trimesh.load(tmp_path / "m.ply", process=False)
    np.testing.assert_array_equal(back.vertices, v.astype(np.float32))
    np.testing.assert_array_equal(back.faces, f)
    with pytest.raises(ValueError, match="face indices"):
        _write.ply_bytes(v, -f)


def test_obj_writer_matches_trimesh_export(tmp_path: pathlib.Path) -> None:
    """The fast OBJ text equals trimesh's OBJ export line for line (comment lines aside) and
    reads back to the same vertices (8 decimals) and faces."""
    import trimesh

    rng = np.random.default_rng(3)
    v = rng.normal(size=(57, 3)).astype(np.float32) * [1.0, 1e-3, 100.0]
    v[0] = [-0.0, 0.0, 1e-9]
    f = np.concatenate([rng.permutation(57), rng.integers(0, 57, size=63)]).reshape(40, 3)
    ours = [ln for ln in _write.obj_bytes(v, f).decode().splitlines() if not ln.startswith("#")]
    ref = trimesh.Trimesh(v.astype(np.float64), f, process=False).export(file_type="obj")
    theirs = [ln for ln in ref.splitlines() if ln and not ln.startswith("#")]
    assert ours == theirs
    _write.write_mesh(tmp_path / "m.obj", v, f)
    back = trimesh.load(tmp_path / "m.obj", process=False, force="mesh")
    np.testing.assert_allclose(back.vertices, v, atol=5e-9)
    np.testing.assert_array_equal(back.faces, f)
