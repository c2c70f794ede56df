"""Keypoint formats: the registry's tables against the published layouts, the conversion to the
SMPLify-X targets, and the MMPose / plain files read through the data folder."""

from __future__ import annotations

import json
import pathlib

import equinox as eqx
import numpy as np
import pytest

from jsmplx import JOINT_NAMES, VERTEX_JOINT_NAMES, keypoints, openpose
from jsmplx._data import scan_data_folder
from jsmplx._openpose_io import KeypointError, parse_keypoints

# SMPL-X output names (REFERENCE §2) in the spelling of the layouts' names
_SMPLX_NAMES = list(JOINT_NAMES) + list(VERTEX_JOINT_NAMES)
_ALIASES = {"rear": "right_ear", "lear": "left_ear", "reye": "right_eye", "leye": "left_eye",
            "nose": "nose", "LBigToe": "left_big_toe", "LSmallToe": "left_small_toe",
            "LHeel": "left_heel", "RBigToe": "right_big_toe", "RSmallToe": "right_small_toe",
            "RHeel": "right_heel"}  # fmt: skip


def _smplx_name(slot: int) -> str:
    """The SMPL-X output joint the OpenPose-137 ``slot`` is fitted to, in layout spelling."""
    jm = openpose.model_joint_map("smplx")
    if slot >= 67:
        return f"face_{slot - 67}"
    name = _SMPLX_NAMES[jm[slot]]
    return _ALIASES.get(name, name)


def test_body_points_map_to_the_smplx_points_of_the_same_name() -> None:
    # Oracle: the names of the published layouts (MMPose / OpenPose docs) against the SMPL-X
    # joint names; only the hips (surface points, not joints) and the derived points differ.
    for name in ("coco17", "coco_wholebody133", "openpose18"):
        f = keypoints.get_format(name)
        for k, kname in enumerate(f.names[:23]):
            if "hip" in kname or kname == "neck" or f.slots[k] < 0:
                continue
            assert _smplx_name(f.slots[k]) == kname, (name, k, kname)


def test_wholebody_layout_facts() -> None:
    f = keypoints.get_format("coco_wholebody133")
    assert f.num_keypoints == 133
    names = f.names
    # MMPose coco_wholebody: 17 body, 6 feet, 68 face (face-0 at 23), hands at 91 and 112
    assert names[17:23] == ("left_big_toe", "left_small_toe", "left_heel", "right_big_toe",
                            "right_small_toe", "right_heel")  # fmt: skip
    assert names[23] == "face_0" and names[90] == "face_67"
    assert names[91] == "left_hand_root" and names[112] == "right_hand_root"
    assert names[95] == "left_hand_thumb4" and names[132] == "right_hand_pinky4"
    jm = openpose.model_joint_map("smplx", use_face_contour=True)
    smplx = list(JOINT_NAMES) + list(VERTEX_JOINT_NAMES)
    # hand root -> SMPL-X wrist, thumb tip and pinky tip -> the tip vertices
    assert smplx[jm[f.slots[91]]] == "left_wrist" and smplx[jm[f.slots[95]]] == "lthumb"
    assert smplx[jm[f.slots[132]]] == "rpinky"
    # 68 face points: 0-16 contour (only with use_face_contour), 17-67 the 51 landmarks
    t = keypoints.to_targets(np.arange(133 * 3.0).reshape(133, 3) + 1, f, use_face_contour=True)
    pts = np.arange(133 * 3.0).reshape(133, 3) + 1
    np.testing.assert_array_equal(t[67:118], pts[23 + 17 : 23 + 68])
    np.testing.assert_array_equal(t[118:135], pts[23 : 23 + 17])


def test_midpoints_and_weights() -> None:
    f = keypoints.get_format("coco17")
    pts = np.zeros((17, 3))
    pts[5] = [10.0, 20.0, 0.9]  # left shoulder
    pts[6] = [30.0, 40.0, 0.5]  # right shoulder
    pts[11] = [12.0, 80.0, 0.8]  # left hip
    o = keypoints.to_openpose137(pts, f)
    np.testing.assert_allclose(o[1], [20.0, 30.0, 0.5])  # neck: midpoint, lower confidence
    np.testing.assert_array_equal(o[8], 0.0)  # one hip missing: no mid-hip
    np.testing.assert_allclose(o[5], pts[5])
    np.testing.assert_allclose(o[2], pts[6])
    pts[12] = [20.0, 84.0, 0.6]
    o = keypoints.to_openpose137(pts, f)
    np.testing.assert_allclose(o[8, :2], [16.0, 82.0])
    assert o[8, 2] == pytest.approx(0.6 * keypoints.MIDHIP_WEIGHT)
    assert o[12, 2] == pytest.approx(0.8) and o[9, 2] == pytest.approx(0.6)  # hips kept...
    assert set(openpose.zero_weight_targets()) >= {9, 12}  # ...with no data weight


def test_ground_truth_through_each_format_gives_the_openpose_targets() -> None:
    # Placing each format's points on a body and mapping them back must give the OpenPose
    # targets of the same body on every row the format has (hips at the joints here).
    rng = np.random.default_rng(0)
    joints = rng.normal(size=(2, 144, 3)) + [0.0, 0.0, 5.0]
    op = openpose.model_joint_map("smplx", use_face_contour=True)
    exact = np.concatenate([joints[:, op, :2], np.ones((2, 135, 1))], -1)
    for name in keypoints.FORMATS:
        f = keypoints.get_format(name)
        p = keypoints.detector_points(f, joints)
        det = np.concatenate([p[..., :2], np.ones_like(p[..., :1])], -1)
        t = keypoints.to_targets(det, f, use_face_contour=True)
        filled = [s for s in f.slots if s >= 0]
        rows = np.flatnonzero(openpose.keypoints_to_targets(
            *(np.isin(np.arange(137), filled)[a:b, None] * np.ones(3)
              for a, b in ((0, 25), (25, 46), (46, 67), (67, 137))), use_face_contour=True
        )[:, 0] > 0)  # fmt: skip
        assert rows.size >= {"openpose25": 25, "openpose18": 18, "coco17": 17}.get(name, 133)
        np.testing.assert_allclose(t[:, rows], exact[:, rows], err_msg=name)


def test_surface_hips_are_lateral_and_below_the_hip_joints() -> None:
    import jsmplx
    from jsmplx import synthetic

    model = jsmplx.load_model(synthetic.model_path())
    v = np.asarray(model.v_template)
    rest = np.asarray(model.j_regressor) @ v  # the joints of the rest pose
    lid, rid = keypoints.lateral_hip_vertices(v, rest)
    lat = (rest[1] - rest[2]) / np.linalg.norm(rest[1] - rest[2])
    up = rest[3] - rest[0]
    for vid, hip, sign in ((lid, rest[1], 1.0), (rid, rest[2], -1.0)):
        d = v[vid] - hip
        assert 0.02 < sign * d @ lat < 0.14  # outside the hip joint, not the hand
        assert d @ up < 0  # below it


def _write(path: pathlib.Path, obj: object) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj))


def _wholebody(rng: np.random.Generator, w: int, h: int) -> np.ndarray:
    xy = rng.uniform([0.2 * w, 0.1 * h], [0.8 * w, 0.9 * h], size=(133, 2))
    return np.concatenate([xy, rng.uniform(0.3, 1.4, size=(133, 1))], 1)


def test_mmpose_and_plain_files_in_a_data_folder(tmp_path: pathlib.Path) -> None:
    from PIL import Image

    rng = np.random.default_rng(3)
    d = tmp_path / "data"
    (d / "images").mkdir(parents=True)
    for stem in ("mm", "plain", "coco", "bad"):
        Image.fromarray(np.zeros((60, 80, 3), np.uint8)).save(d / "images" / f"{stem}.png")
    a, b = _wholebody(rng, 80, 60), _wholebody(rng, 80, 60)
    # MMPose inferencer, pred_out_dir: a list of instances with [x, y] and separate scores
    _write(d / "keypoints" / "mm.json", [
        {"keypoints": a[:, :2].tolist(), "keypoint_scores": a[:, 2].tolist(),
         "bbox": [[1.0, 2.0, 70.0, 55.0]], "bbox_score": 0.9},
        {"keypoints": b[:, :2].tolist(), "keypoint_scores": b[:, 2].tolist(),
         "bbox": [[0.0, 0.0, 10.0, 10.0]], "bbox_score": 0.3},
    ])  # fmt: skip
    # plain layout, [x, y, score] triplets, with a NaN point; and a COCO-17 inferencer result
    c = a.copy()
    c[40] = np.nan
    _write(d / "keypoints" / "plain_keypoints.json",
           {"people": [{"keypoints": np.nan_to_num(c, nan=-1.0).tolist(), "person_id": 4}]})
    text = (d / "keypoints" / "plain_keypoints.json").read_text().replace("-1.0", "NaN", 3)
    (d / "keypoints" / "plain_keypoints.json").write_text(text)
    coco = a[:17]
    _write(d / "keypoints" / "coco.json", {"predictions": [[
        {"keypoints": coco[:, :2].tolist(), "keypoint_scores": coco[:, 2].tolist()}]]})
    _write(d / "keypoints" / "bad.json", [{"keypoints": a[:20].tolist()}])
    scan = scan_data_folder(d)
    assert scan.formats == {"coco17": 1, "coco_wholebody133": 2}
    rows = {(r.frame, r.person): r for r in scan.rows}
    assert set(rows) == {("mm", 0), ("mm", 1), ("plain", 0), ("coco", 0)}
    capped = np.minimum(a[:, 2], 1.0)  # scores above 1 capped (model scores, not probabilities)
    capped_pts = np.concatenate([a[:, :2], capped[:, None]], 1)
    expect = keypoints.to_targets(capped_pts, "coco_wholebody133")
    np.testing.assert_allclose(rows[("mm", 0)].keypoints, expect, rtol=1e-6, atol=1e-4)
    assert rows[("plain", 0)].raw.person_id == 4
    assert scan.repairs["nonfinite"] == 1 and scan.repairs["clipped_above_one"] > 0
    (fail,) = scan.failures
    assert fail.file.endswith("bad.json") and "20 keypoints per person match no known format" in (
        fail.message()
    )
    forced = scan_data_folder(d, keypoint_format="coco17")
    assert {r.frame for r in forced.rows} == {"coco"}
    assert any("133 points, coco17 has 17" in f.message() for f in forced.failures)


def test_generic_person_errors_are_one_line() -> None:
    fk = parse_keypoints(
        {"people": [{"keypoints": [[1, 2]] * 17}, {"keypoints": "x"}, {"bbox": []}]}, "k.json"
    )
    msgs = [str(e) for e in fk.errors]
    assert "has [x, y] keypoints but no keypoint_scores" in msgs[0]
    assert "keypoints is a str" in msgs[1] and "keypoints is missing" in msgs[2]
    assert all(m.startswith("k.json: people[") and "\n" not in m for m in msgs)
    with pytest.raises(KeypointError, match="top level is a list, but not of keypoint instances"):
        parse_keypoints([1, 2], "k.json")


# --------------------------------------------------------------------------- surface targets


@pytest.fixture(scope="module")
def body() -> dict:
    """The procedural body (official size, float64), a posed person in front of the camera and
    the COCO-17 detections of it that the synthetic detector makes (hips on the surface)."""
    import jax.numpy as jnp

    import jsmplx
    from jsmplx import synthetic

    model = jsmplx.load_model(synthetic.model_path(), dtype=jnp.float64)
    rng = np.random.default_rng(7)
    hands = model.hand_dim
    v = jsmplx.FitVariables(
        transl=jnp.asarray([0.05, 0.2, 4.0]), global_orient=jnp.asarray([3.0, 0.2, 0.1]),
        body=jnp.asarray(rng.normal(scale=0.2, size=63)),
        betas=jnp.asarray(rng.normal(scale=0.5, size=model.num_betas)),
        expression=jnp.zeros(model.num_expression_coeffs), jaw_pose=jnp.zeros(3),
        leye_pose=jnp.zeros(3), reye_pose=jnp.zeros(3), left_hand_pose=jnp.zeros(hands),
        right_hand_pose=jnp.zeros(hands),
    )  # fmt: skip
    base = jsmplx.make_problem(model, jsmplx.BodyPrior(kind="l2"))
    params, _ = jsmplx._objective.body_params(base, v)
    out = jsmplx.forward(model, params)
    joints, verts = np.asarray(out.joints), np.asarray(out.vertices)
    rest = np.asarray(model.v_template)
    hip_ids = keypoints.lateral_hip_vertices(rest, np.asarray(model.j_regressor) @ rest)
    f, size = 1500.0, np.array([640.0, 640.0])
    full = np.zeros((144, 3))  # detector_points reads the 144-joint layout (contour unused)
    full[: joints.shape[0]] = joints
    p3 = keypoints.detector_points("coco17", full, verts, hip_ids)
    uv = f * p3[:, :2] / p3[:, 2:] + size / 2
    det = np.concatenate([uv, np.ones((17, 1))], 1)
    return dict(model=model, v=v, base=base, params=params, joints=joints, verts=verts,
                hip_ids=hip_ids, f=f, size=size, det=det)  # fmt: skip


def _frame(b: dict, targets: np.ndarray):
    import jax.numpy as jnp

    import jsmplx

    return jsmplx.FrameData(
        keypoints=jnp.asarray(targets[:, :2]), confidence=jnp.asarray(targets[:, 2]),
        focal_length=jnp.asarray(b["f"]), center=jnp.asarray(b["size"] / 2),
        image_height=jnp.asarray(b["size"][1]), init_depth=jnp.asarray(4.0),
    )  # fmt: skip


def test_surface_points_are_the_posed_vertices_of_the_full_forward_pass(body: dict) -> None:
    import jax

    from jsmplx._objective import mesh_points, model_points, with_surface_targets

    b = body
    # a vertex, a barycentric point and a vertex pair's midpoint
    ids = np.array([[b["hip_ids"][0]] * 3, [100, 2000, 5000], [9000, 300, 300]])
    bary = np.array([[1.0, 0.0, 0.0], [0.2, 0.3, 0.5], [0.5, 0.5, 0.0]])
    prob = with_surface_targets(b["base"], (9, 12, 8), ids, bary, (1.0, 0.5, 2.0))
    n = b["model"].num_output_joints
    pts = np.asarray(jax.jit(model_points)(prob, b["params"]))
    oracle = np.einsum("scd,sc->sd", b["verts"][ids], bary)  # full forward pass, numpy
    np.testing.assert_allclose(pts[:n], b["joints"], atol=1e-10)
    np.testing.assert_allclose(pts[n:], oracle, atol=1e-10)
    np.testing.assert_allclose(mesh_points(prob, b["joints"], b["verts"]), pts, atol=1e-10)
    jm, w = np.asarray(prob.joint_map), np.asarray(prob.base_weights)
    np.testing.assert_array_equal(jm[[9, 12, 8]], [n, n + 1, n + 2])
    np.testing.assert_array_equal(w[[9, 12, 8]], [1.0, 0.5, 2.0])
    base_jm = np.asarray(b["base"].joint_map)
    assert (jm[:8] == base_jm[:8]).all() and (jm[13:] == base_jm[13:]).all()
    assert prob.surface.vertices.v_template.shape[0] == 6  # only the distinct vertices posed
    with pytest.raises(ValueError, match="sum to 1"):
        with_surface_targets(b["base"], (9,), [[1, 2, 3]], [[0.5, 0.2, 0.2]])


def test_surface_data_term_against_numpy_and_finite_differences(body: dict) -> None:
    import jax
    import jax.numpy as jnp

    import jsmplx
    from jsmplx._objective import data_term, model_points, objective

    b = body
    prob = keypoints.format_problem(b["base"], "coco17")
    rng = np.random.default_rng(2)
    t = keypoints.to_targets(b["det"], "coco17")
    t[:, :2] += rng.normal(scale=30.0, size=t[:, :2].shape)  # residuals around rho = 100 px
    data = _frame(b, t)
    w = jsmplx._objective.stage(jsmplx.default_schedule(jnp.float64), 4)
    # numpy oracle of the GMoF term on the full forward pass (REFERENCE §6)
    ids = np.asarray(prob.surface.vertex_ids)[np.asarray(prob.surface.corners)][:, 0]
    pts = np.concatenate([b["joints"], b["verts"][ids]])[np.asarray(prob.joint_map)]
    proj = b["f"] * pts[:, :2] / pts[:, 2:] + b["size"] / 2
    r2 = (t[:, :2] - proj) ** 2
    jw = np.asarray(prob.base_weights) * np.where(np.asarray(prob.is_hand), 2.0,
                                                  np.where(np.asarray(prob.is_face), 2.0, 1.0))
    expect = (1000.0 / 640.0) ** 2 * np.sum((jw * t[:, 2])[:, None] ** 2 * 1e4 * r2 / (r2 + 1e4))
    term = jax.jit(lambda pr, d: data_term(pr, model_points(pr, b["params"]), d, w))
    got = float(term(prob, data))
    assert got == pytest.approx(expect, rel=1e-10)
    # the hips now carry weight: the term differs from the base problem's by their share
    hips = (1000.0 / 640.0) ** 2 * np.sum(1e4 * r2[[9, 12]] / (r2[[9, 12]] + 1e4))
    base_term = float(term(b["base"], data))
    assert got - base_term == pytest.approx(hips, rel=1e-9)
    with pytest.raises(ValueError, match="model_points"):  # joints without the surface points
        data_term(prob, model_points(b["base"], b["params"]), data, w)

    def f(transl):
        v = eqx.tree_at(lambda q: q.transl, b["v"], transl)
        return objective(v, data, w, prob)[1]["data"]

    g = np.asarray(jax.jit(jax.grad(f))(b["v"].transl))
    fj = jax.jit(f)
    for k in range(3):
        e = np.zeros(3)
        e[k] = 1e-6
        fd = (fj(b["v"].transl + e) - fj(b["v"].transl - e)) / 2e-6
        assert g[k] == pytest.approx(float(fd), rel=1e-9)  # measured <= 6.5e-10 (x64)


def test_surface_hips_known_optimum(body: dict) -> None:
    # Exact COCO-17 detections of a body whose hips sit on the lateral hip vertices: at the
    # true variables the data term is zero only where the hips are fitted to those vertices
    # (fitting them to the SMPL-X hip joints leaves a residual); from a shifted and turned
    # camera, the data term alone brings the body back onto its detections.
    import jax
    import jax.numpy as jnp

    import jsmplx
    from jsmplx._objective import camera_objective, model_points, objective
    from jsmplx._solver import minimize

    b = body
    prob = keypoints.format_problem(b["base"], "coco17")
    assert keypoints.format_problem(b["base"], "openpose25") is b["base"]
    data = _frame(b, keypoints.to_targets(b["det"], "coco17"))
    w = jsmplx._objective.stage(jsmplx.default_schedule(jnp.float64), 2)
    w0 = eqx.tree_at(lambda q: q.data, jax.tree_util.tree_map(jnp.zeros_like, w),
                     jnp.asarray(1.0))  # the data term alone  # fmt: skip
    e_data = jax.jit(lambda pr: objective(b["v"], data, w0, pr)[1]["data"])
    assert float(e_data(prob)) < 1e-18
    joints_prob = jsmplx.make_problem(b["model"], jsmplx.BodyPrior(kind="l2"), ignore_targets=(1,))
    assert float(e_data(joints_prob)) > 1.0
    # the camera stage's rigid shortcut holds for surface points too
    zero = eqx.tree_at(lambda q: (q.transl, q.global_orient), b["v"],
                       (jnp.zeros(3), jnp.zeros(3)))  # fmt: skip
    rest = jax.jit(model_points)(prob, jsmplx._objective.body_params(prob, zero)[0])
    cam = jax.jit(lambda r: camera_objective(b["v"], data, w, prob, r)[0])
    a, c = cam(None), cam(rest)
    assert float(a) == pytest.approx(float(c), rel=1e-9, abs=1e-9)
    def place(y):
        return eqx.tree_at(lambda q: (q.transl, q.global_orient), b["v"], y)

    fn = lambda y, args: objective(place(y), data, w0, prob)[0]  # noqa: E731
    start = (b["v"].transl + jnp.asarray([0.03, -0.02, 0.1]),
             b["v"].global_orient + jnp.asarray([0.05, -0.1, 0.05]))  # fmt: skip
    y, _ = jax.jit(lambda s: minimize(fn, s, max_steps=100, rtol=0.0, window=1))(start)
    pts = np.asarray(model_points(prob, jsmplx._objective.body_params(prob, place(y))[0]))
    hips = pts[np.asarray(prob.joint_map)[[9, 12]]]
    uv = b["f"] * hips[:, :2] / hips[:, 2:] + b["size"] / 2
    # round-off level: measured 1e-9 px and 5e-11 m (x64)
    np.testing.assert_allclose(uv, b["det"][[12, 11], :2], atol=1e-8)  # rows RHip, LHip
    np.testing.assert_allclose(np.asarray(y[0]), np.asarray(b["v"].transl), atol=1e-9)


def test_cli_fit_with_keypoint_format_coco17_fits_the_surface_hips(tmp_path: pathlib.Path) -> None:
    # As users run it (a subprocess: float32 without x64), at small settings: a COCO-17 file
    # of a synthetic person, `jsmplx fit --keypoint-format coco17`. The fitted 2D points of the
    # hip rows are the projections of the fitted mesh's lateral hip vertices (oracle: the
    # written mesh and camera), not of its hip joints.
    import os
    import subprocess
    import sys

    import jax.numpy as jnp

    import jsmplx
    from jsmplx import synthetic

    es = jsmplx.make_eval_set(1, seed=3)
    model = jsmplx.load_model(synthetic.model_path(), dtype=jnp.float32)
    rest = np.asarray(model.v_template)
    ids = keypoints.lateral_hip_vertices(rest, np.asarray(model.j_regressor) @ rest)
    p3 = keypoints.detector_points("coco17", es.joints, es.vertices, ids)[0]
    f = float(es.focal_lengths[0])
    uv = f * p3[:, :2] / p3[:, 2:] + es.image_sizes[0] / 2
    _write(tmp_path / "data" / "keypoints" / "a_keypoints.json",
           {"people": [{"keypoints": np.concatenate([uv, np.ones((17, 1))], 1).tolist()}]})
    root = pathlib.Path(__file__).resolve().parents[1]
    env = {**os.environ, "PYTHONPATH": str(root)}
    w, h = (str(int(x)) for x in es.image_sizes[0])
    cmd = [sys.executable, "-m", "jsmplx", "fit", "--data-folder", str(tmp_path / "data"),
           "--output-folder", str(tmp_path / "out"), "--keypoint-format", "coco17",
           "--image-size", w, h, "--focal-length", str(f), "--maxiters", "3", "--hypotheses",
           "1", "--no-collision", "--no-render", "--no-progress", "-q"]  # fmt: skip
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    with np.load(tmp_path / "out" / "results" / "a" / "000.npz") as z:
        assert str(z["keypoint_format"]) == "coco17"
        t, c = z["camera_translation"].reshape(3), z["camera_center"]
        verts, joints = z["vertices"].reshape(-1, 3) + t, z["joints_3d"].reshape(-1, 3) + t
        fitted = z["joints_2d"]
    for row, vid, joint in ((12, ids[0], 1), (9, ids[1], 2)):  # LHip, RHip
        on_surface = f * verts[vid, :2] / verts[vid, 2] + c
        at_joint = f * joints[joint, :2] / joints[joint, 2] + c
        np.testing.assert_allclose(fitted[row], on_surface, atol=1e-3)
        assert np.abs(on_surface - at_joint).max() > 5.0  # measured 17-19 px apart


def test_engine_fits_each_keypoint_format_with_its_own_problem(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # A batch mixing OpenPose and COCO-17 persons: the real engine calls fit() once per format,
    # with the format's problem (surface hips for coco17 only), and puts the results back in
    # slot order. fit() is replaced by a recorder (the fit itself is tested above and in
    # test_fit.py); its outputs encode the slot they came from.
    from jsmplx import _engine
    from jsmplx._config import FitConfig
    from jsmplx._data import Batch, PersonRow
    from jsmplx._openpose_io import PersonKeypoints
    from jsmplx._pipeline import EngineOptions

    eng = _engine.make_engine(EngineOptions(FitConfig(interpenetration=False), "neutral", None,
                                            None, 118, 3))  # fmt: skip
    calls = []
    nv, nj = eng.model.num_vertices, eng.model.num_output_joints

    def fake_fit(model, targets, sizes, *, problem, **kw):
        calls.append(problem)
        p = targets.shape[0]
        tag = targets[:, 0, 0].astype(np.float64)  # slot id, written into the nose x below
        out = {f"var_{k}": np.zeros((p, 3)) + tag[:, None] for k in (
            "transl", "betas", "global_orient", "body", "left_hand_pose", "right_hand_pose",
            "jaw_pose", "leye_pose", "reye_pose", "expression")}  # fmt: skip
        out["var_transl"] = np.tile([0.0, 0.0, 5.0], (p, 1)) + tag[:, None] * [1.0, 0.0, 0.0]
        rng = np.random.default_rng(0)
        out.update(
            body_pose=np.zeros((p, 63)), full_pose=np.zeros((p, 165)),
            joints=rng.normal(size=(p, nj, 3)) * 0.3 + out["var_transl"][:, None],
            vertices=rng.normal(size=(p, nv, 3)) * 0.3 + out["var_transl"][:, None],
            loss=tag, stage_losses=np.zeros((p, 5)), valid=np.ones(p, bool),
            flipped=np.zeros(p, bool), stage_steps=np.zeros((p, 6), int),
            stage_capped=np.zeros((p, 6), bool), collision_overflow=tag == 1.0,
            hypothesis=np.zeros(p, int),
            hypothesis_names=[f"h{int(t)}" for t in tag], hypothesis_losses=np.zeros((p, 8)),
            hypothesis_prune_losses=np.zeros((p, 8)),
        )  # fmt: skip
        return out

    monkeypatch.setattr(_engine, "fit", fake_fit)
    fmts = ("openpose25", "coco17", "openpose25")
    kp = np.zeros((3, 118, 3), np.float32)
    kp[:, 0] = [[0.0, 0.0, 1.0], [1.0, 0.0, 1.0], [2.0, 0.0, 1.0]]
    z = np.zeros((1, 3), np.float32)
    rows = tuple(
        PersonRow(f"f{i}", 0, kp[i], (64, 48), "neutral", pathlib.Path("k.json"), None,
                  PersonKeypoints(0, z, z, z, z, keypoint_format=fm))
        for i, fm in enumerate(fmts)
    )  # fmt: skip
    batch = Batch("neutral", kp, np.tile([64, 48], (3, 1)), np.ones(3, bool), rows)
    res = eng.fit_batch(batch)
    assert [c.surface is not None for c in calls] == [False, True]  # one call per format
    assert [r.extras["hypothesis_name"] for r in res] == ["h0", "h1", "h2"]  # slot order
    # fit's collision-buffer overflow reaches the slot it belongs to (slot 1's fit overflowed)
    assert [r.extras["collision_overflow"] for r in res] == [False, True, False]
    assert [float(r.camera_translation[0]) for r in res] == [0.0, 1.0, 2.0]
    ids = eng.problem_for("coco17").surface.vertex_ids
    hips = keypoints.surface_targets("coco17", eng.model)[1][:, 0]
    assert set(np.asarray(ids).tolist()) == set(hips.tolist())
    f, c = eng.options.config.focal_length, np.array([32.0, 24.0])
    for i, r in enumerate(res):
        cam = r.vertices + r.camera_translation
        on_surface = f * cam[hips, :2] / cam[hips, 2:] + c
        joints = r.joints_3d + r.camera_translation
        at_joints = f * joints[[1, 2], :2] / joints[[1, 2], 2:] + c
        # rows 12 (LHip) and 9 (RHip): surface points for coco17, hip joints for OpenPose
        np.testing.assert_allclose(r.joints_2d[[12, 9]], on_surface if i == 1 else at_joints,
                                   rtol=1e-6)  # fmt: skip
