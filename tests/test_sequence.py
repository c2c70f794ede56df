"""Video fitting (jsmplx.sequence): temporal terms, tracking, windows, AMASS files, the CLI.

Oracles: numpy finite differences and central finite differences of the gradient for the
temporal terms; the public per-frame objective for the per-frame part of the sequence
objective; the true identities of synthetic crossings for the tracker; REFERENCE §11 (the
AMASS SMPL-X layout) and §2 (the 165-D pose order) for the animation files; the ground truth of
the synthetic video for the command-line demo.
"""

from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jsmplx
import jsmplx._cli
from jsmplx import sequence as sq

ROOT = pathlib.Path(__file__).resolve().parents[1]


# ------------------------------------------------------------------------- temporal terms


def _weights(a: float, b: float, c: float, d: float) -> sq.TemporalWeights:
    return sq.default_temporal_weights(a, b, c, d, dtype=jnp.float64)


def test_temporal_terms_match_numpy() -> None:
    rng = np.random.default_rng(0)
    j, p, t = rng.normal(size=(7, 5, 3)), rng.normal(size=(7, 4)), rng.normal(size=(7, 3))
    got = sq.temporal_terms(jnp.asarray(j), jnp.asarray(p), jnp.asarray(t), _weights(2, 3, 5, 7))
    rel = j - j[:, :1]
    vel = sum(np.sum((rel[i + 1] - rel[i]) ** 2) for i in range(6))
    acc = sum(np.sum((j[i + 1] - 2 * j[i] + j[i - 1]) ** 2) for i in range(1, 6))
    pv = sum(np.sum((p[i + 1] - p[i]) ** 2) for i in range(6))
    ta = sum(np.sum((t[i + 1] - 2 * t[i] + t[i - 1]) ** 2) for i in range(1, 6))
    np.testing.assert_allclose(float(got["joint_velocity"]), 4 * vel, rtol=1e-12)
    np.testing.assert_allclose(float(got["joint_acceleration"]), 9 * acc, rtol=1e-12)
    np.testing.assert_allclose(float(got["pose_velocity"]), 25 * pv, rtol=1e-12)
    np.testing.assert_allclose(float(got["transl_acceleration"]), 49 * ta, rtol=1e-12)
    # constant-velocity motion has no acceleration cost; a root-only translation no velocity cost
    line = np.arange(7.0)[:, None, None] * np.ones((1, 5, 3))
    zero = sq.temporal_terms(jnp.asarray(line), jnp.zeros((7, 4)), jnp.asarray(line[:, 0]),
                             _weights(1, 1, 1, 1))  # fmt: skip
    for k in ("joint_velocity", "joint_acceleration", "transl_acceleration"):
        assert float(zero[k]) == 0.0
    with pytest.raises(ValueError, match="order"):
        sq.difference(jnp.zeros(4), 3)


def test_temporal_gradient_matches_finite_differences() -> None:
    rng = np.random.default_rng(1)
    j0, p0, t0 = rng.normal(size=(6, 4, 3)), rng.normal(size=(6, 2)), rng.normal(size=(6, 3))
    w = _weights(0.7, 1.3, 0.4, 2.0)
    f = jax.jit(lambda j, p, t: sum(sq.temporal_terms(j, p, t, w).values()))
    g = jax.grad(f, argnums=(0, 1, 2))(jnp.asarray(j0), jnp.asarray(p0), jnp.asarray(t0))
    eps = 1e-6
    for arg, x0 in enumerate((j0, p0, t0)):
        for idx in [(0,) * x0.ndim, tuple(s - 1 for s in x0.shape), (2,) + (1,) * (x0.ndim - 1)]:
            args = [j0.copy(), p0.copy(), t0.copy()]
            args[arg][idx] += eps
            hi = float(f(*map(jnp.asarray, args)))
            args[arg][idx] -= 2 * eps
            lo = float(f(*map(jnp.asarray, args)))
            np.testing.assert_allclose(float(g[arg][idx]), (hi - lo) / (2 * eps), rtol=1e-6,
                                       atol=1e-7)  # fmt: skip


# ------------------------------------------------------------------------------- tracking


def _crossing(n: int = 40, seed: int = 0, occlude: range = range(18, 23)):
    """Two synthetic skeletons (25 points) crossing in the image, listed in random order,
    person 1 undetected during ``occlude``; returns detections and the true person of each."""
    rng = np.random.default_rng(seed)
    shape = rng.normal(scale=[20.0, 60.0], size=(25, 2))
    dets, truth = [], []
    for f in range(n):
        people = []
        for p, (x0, x1, y, s) in enumerate([(100, 500, 240, 1.0), (520, 80, 250, 0.8)]):
            if p == 1 and f in occlude:
                continue
            c = np.array([x0 + (x1 - x0) * f / (n - 1), y])
            kp = np.c_[c + s * shape + rng.normal(scale=3.0, size=(25, 2)), np.ones(25)]
            kp[rng.random(25) < 0.1] = 0.0
            people.append((p, kp))
        order = rng.permutation(len(people))
        dets.append([people[k][1] for k in order])
        truth.append([people[k][0] for k in order])
    return dets, truth


def test_tracking_keeps_identities_through_a_crossing() -> None:
    for seed in range(3):
        dets, truth = _crossing(seed=seed)
        tracks = sq.track_persons(dets)
        assert len(tracks) == 2
        assert sq.identity_switches(tracks, truth) == 0
        assert sorted(len(t.frames) for t in tracks) == [35, 40]  # 5 frames occluded


def test_tracking_by_nearest_box_alone_would_switch() -> None:
    # the oracle for the prediction step: without the velocity (smoothing 0) the tracker
    # matches against the last position, and a long occlusion during the crossing swaps ids
    dets, truth = _crossing(seed=0, occlude=range(15, 26))
    assert sq.identity_switches(sq.track_persons(dets), truth) == 0
    assert sq.identity_switches(sq.track_persons(dets, smoothing=0.0), truth) > 0


def test_tracking_by_person_id_and_gap_break() -> None:
    dets, truth = _crossing(seed=1, occlude=range(0))
    # OpenPose ids 7 and 8 that swap persons at frame 20: the tracks follow the ids, not
    # the geometry (which the Hungarian path follows: it keeps the true persons)
    ids = [[7 + (p if f < 20 else 1 - p) for p in tr] for f, tr in enumerate(truth)]
    tracks = sq.track_persons(dets, ids)
    assert sorted(t.person_id for t in tracks) == [7, 8]
    for t in tracks:
        got = {ids[f][d] for f, d in zip(t.frames, t.detections, strict=True)}
        assert got == {t.person_id}
    assert sq.identity_switches(tracks, truth) == 2
    assert sq.identity_switches(sq.track_persons(dets), truth) == 0
    # a gap longer than max_gap ends a track
    one = [[fr[tr.index(0)]] if not 10 <= f < 30 else []
           for f, (fr, tr) in enumerate(zip(dets, truth, strict=True))]  # fmt: skip
    assert len(sq.track_persons(one, max_gap=15)) == 2
    assert len(sq.track_persons(one, max_gap=25)) == 1


def test_match_cost_and_identity_switch_count() -> None:
    kp = np.c_[np.random.default_rng(0).normal(size=(25, 2)) * 50 + 200, np.ones(25)]
    assert sq.match_cost(kp, kp) == pytest.approx(0.0)
    assert sq.match_cost(kp, np.zeros((25, 3))) == float("inf")
    t = [sq.Track(0, np.arange(4), np.array([0, 0, 1, 1])),
         sq.Track(1, np.arange(4), np.array([1, 1, 0, 0]))]  # fmt: skip
    truth = [[0, 1]] * 4  # the tracks swap persons once at frame 2: one switch per person
    assert sq.identity_switches(t, truth) == 2


# ---------------------------------------------------------------------- windows, blending


def test_windows_cover_and_blend_exactly() -> None:
    assert list(sq.window_starts(10, 16, 12)) == [0]
    assert list(sq.window_starts(40, 16, 12)) == [0, 12, 24]
    assert list(sq.window_starts(41, 16, 12)) == [0, 12, 24, 25]
    sig = np.random.default_rng(0).normal(size=(41, 2))
    starts = sq.window_starts(41, 16, 12)
    windows = np.stack([sig[s : s + 16] for s in starts])
    np.testing.assert_allclose(sq.blend_windows(windows, starts, 41), sig, rtol=1e-12)
    # two disagreeing windows: the overlap moves from one to the other by the triangle weights
    b = sq.blend_windows(np.stack([np.zeros(4), np.ones(4)]), np.array([0, 2]), 6)
    np.testing.assert_allclose(b, [0, 0, 1 / 3, 2 / 3, 1, 1])  # weights (2, 1) then (1, 2)


def test_interpolate_missing() -> None:
    t = np.arange(9.0)
    seen = np.array([0, 1, 1, 0, 0, 1, 0, 1, 0], bool)
    lin = np.c_[2 * t + 1, -t]
    got = sq.interpolate_missing(np.where(seen[:, None], lin, 99.0), seen)
    inside = slice(1, 8)
    np.testing.assert_allclose(got[inside], lin[inside])
    np.testing.assert_allclose(got[0], lin[1])  # constant beyond the first seen row
    near = sq.interpolate_missing(np.where(seen[:, None], lin, 99.0), seen, nearest=True)
    np.testing.assert_allclose(near[3], lin[2])


# ------------------------------------------------------------------ the sequence objective


@pytest.fixture(scope="module")
def small_problem(golden: pathlib.Path):
    meta = json.loads((golden / "smplx_cases.json").read_text())
    model = jsmplx.load_model(golden / "model.npz", vertex_ids=meta["vertex_ids"],
                              num_pca_comps=6, dtype=jnp.float64)  # fmt: skip
    return model, jsmplx.make_problem(model, jsmplx.BodyPrior(kind="l2"))


def _window(model, w: int, seed: int):
    rng = np.random.default_rng(seed)
    z = lambda *s: jnp.asarray(0.1 * rng.normal(size=s))  # noqa: E731
    sv = sq.SequenceVariables(
        betas=z(model.num_betas), transl=z(w, 3) + jnp.array([0.0, 0.0, 5.0]),
        global_orient=z(w, 3) + jnp.array([np.pi, 0, 0]), body=z(w, 63),
        expression=z(w, model.num_expression_coeffs), jaw_pose=z(w, 3), leye_pose=z(w, 3),
        reye_pose=z(w, 3), left_hand_pose=z(w, model.hand_dim),
        right_hand_pose=z(w, model.hand_dim),
    )  # fmt: skip
    n = 118
    kp = rng.uniform(100, 500, size=(w, n, 2))
    conf = rng.uniform(0.2, 1.0, size=(w, n))
    conf[1] = 0.0  # a frame without a detection
    data = jsmplx.FrameData(keypoints=jnp.asarray(kp), confidence=jnp.asarray(conf),
                            focal_length=jnp.full(w, 1000.0), center=jnp.full((w, 2), 300.0),
                            image_height=jnp.full(w, 600.0), init_depth=jnp.zeros(w))  # fmt: skip
    return sv, data


def test_sequence_objective_is_per_frame_objective_plus_temporal(small_problem) -> None:
    model, problem = small_problem
    sv, data = _window(model, 5, 0)
    w = jsmplx.stage(jsmplx.default_schedule(jnp.float64), 3)
    tw = _weights(3.0, 5.0, 2.0, 7.0)
    total, terms = jax.jit(sq.sequence_objective)(sv, data, w, tw, problem)
    fv = sq.frame_variables(sv)
    one = jax.jit(lambda v, d: jsmplx.objective(v, d, w, problem))
    per = 0.0
    for i in range(5):
        v = jax.tree_util.tree_map(lambda x, i=i: x[i], fv)
        d = jax.tree_util.tree_map(lambda x, i=i: x[i], data)
        per += float(one(v, d)[0])
        np.testing.assert_array_equal(np.asarray(v.betas), np.asarray(sv.betas))
    temporal = sum(float(terms[k]) for k in ("joint_velocity", "joint_acceleration",
                                             "pose_velocity", "transl_acceleration"))  # fmt: skip
    np.testing.assert_allclose(float(total) - temporal, per, rtol=1e-10)
    assert temporal > 0
    # the undetected frame contributes priors only: its data term is zero
    zero = jax.tree_util.tree_map(lambda x: x[1], data)
    v1 = jax.tree_util.tree_map(lambda x: x[1], fv)
    assert float(one(v1, zero)[1]["data"]) == 0.0


# ---------------------------------------------------------------------------- AMASS files


def test_amass_layout(tmp_path: pathlib.Path) -> None:
    rng = np.random.default_rng(0)
    t = 6
    root, body, jaw, eyes, hands = (rng.normal(size=(t, n)) for n in (3, 63, 3, 6, 90))
    poses = np.concatenate([root, body, jaw, eyes, hands], 1)  # REFERENCE §2 order
    arr = sq.amass_arrays(poses, rng.normal(size=(t, 3)), rng.normal(size=10), gender="female",
                          frame_rate=25.0, extra={"missing": np.arange(t) == 2})  # fmt: skip
    path = sq.write_amass(tmp_path / "a" / "track.npz", arr)
    back = dict(np.load(path, allow_pickle=False))
    assert back["poses"].shape == (t, 165) and back["trans"].shape == (t, 3)
    np.testing.assert_array_equal(back["root_orient"], root)
    np.testing.assert_array_equal(back["pose_body"], body)
    np.testing.assert_array_equal(back["pose_jaw"], jaw)
    np.testing.assert_array_equal(back["pose_eye"], eyes)
    np.testing.assert_array_equal(back["pose_hand"], hands)
    assert str(back["gender"]) == "female" and str(back["surface_model_type"]) == "smplx"
    assert float(back["mocap_frame_rate"]) == 25.0 == float(back["mocap_framerate"])
    assert back["betas"].shape == (10,) and list(back["missing"]) == [0, 0, 1, 0, 0, 0]
    assert set(sq.read_amass(path)) == set(back)
    with pytest.raises(ValueError, match="165"):
        sq.amass_arrays(poses[:, :156], arr["trans"], arr["betas"])


def test_motion_is_smooth_and_turns() -> None:
    pose, yaw = sq.motion_angles(300)
    assert pose.shape == (300, 63) and yaw.shape == (300,)
    acc = np.abs(np.diff(pose, 2, axis=0)).max()
    assert acc < 0.03  # rad/frame² at 30 frames/s: measured 0.0197 (the reach)
    assert np.abs(np.diff(pose, 1, axis=0)).max() > 0.05  # it moves: hips swing
    assert np.ptp(yaw) > np.deg2rad(50)  # it turns


# ------------------------------------------------------------------------ command line


def test_cli_demo_sequence(tmp_path: pathlib.Path) -> None:
    """`jsmplx demo --sequence` at a tiny size, in a float32 process (no x64): two tracks,
    identities kept, the occluded frames filled and flagged, AMASS files readable."""
    cfg = tmp_path / "tiny.yaml"
    cfg.write_text("sequence_init_iters: 3\nsequence_iters: 3\nmaxiters: 3\n"
                   "sequence_window: 8\nsequence_stride: 6\n")  # fmt: skip
    out = tmp_path / "demo"
    env = {**os.environ, "PYTHONPATH": str(ROOT), "JAX_ENABLE_X64": "0"}
    cmd = [sys.executable, "-m", "jsmplx", "demo", "--sequence", "--frames", "12",
           "--output-folder", str(out), "--config", str(cfg), "--no-compile-cache"]  # fmt: skip
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads((out / "report.json").read_text())
    assert report["tracks"] == 2 and report["identity_switches"] == 0
    assert "frames/s" in proc.stdout
    gt = np.load(out / "data" / "ground_truth" / "sequence.npz")
    filled = {m["person"]: m["missing_frames"] for m in report["track_accuracy"]}
    assert filled == {0: 0, 1: int((~gt["person1.detected"]).sum())} and filled[1] > 0
    summary = json.loads((out / "sequence_summary.json").read_text())
    assert summary["tracks"][0]["betas"] != summary["tracks"][1]["betas"]
    for tr in summary["tracks"]:
        a = sq.read_amass(out / tr["animation"])
        assert a["poses"].shape == (12, 165) and a["trans"].shape == (12, 3)
        assert a["betas"].shape == (10,) and str(a["surface_model_type"]) == "smplx"
        assert np.all(np.isfinite(a["poses"]))
        missing = a["missing"].astype(bool)
        if missing.any():  # the far person, occluded mid-sequence: flagged frame by frame
            np.testing.assert_array_equal(~missing, gt["person1.detected"])
        for f in range(12):  # one shape on every frame of the track
            res = np.load(out / "results" / f"seq_{f:05d}" / f"{tr['track']:03d}.npz")
            np.testing.assert_allclose(res["betas"][0], a["betas"], rtol=1e-6)
        frame = tr["missing_frames"][0] if tr["missing_frames"] else tr["first_frame"]
        res = np.load(out / "results" / frame / f"{tr['track']:03d}.npz")
        assert bool(res["missing_detection"]) == bool(tr["missing_frames"])


def test_cli_fit_sequence_bad_input(tmp_path: pathlib.Path) -> None:
    """Bad keypoint files are named in one line each; with nothing left to fit the exit code
    says so and the summary is still written."""
    kp = tmp_path / "data" / "keypoints"
    kp.mkdir(parents=True)
    (kp / "f_00000_keypoints.json").write_text("{not json")
    (kp / "f_00001_keypoints.json").write_text(json.dumps({"people": [
        {"person_id": [3], "pose_keypoints_2d": [0.0] * 75}]}))  # fmt: skip
    out = tmp_path / "out"
    code = jsmplx._cli.main(["fit", "--sequence", "--data-folder", str(tmp_path / "data"),
                             "--output-folder", str(out), "--image-size", "64", "48", "-q",
                             "--no-compile-cache"])  # fmt: skip
    assert code == 3
    summary = json.loads((out / "sequence_summary.json").read_text())
    assert summary["frames"] == 2 and summary["tracks"] == []
    problems = summary["problems"]
    assert any("f_00000_keypoints.json" in p and "cannot read" in p for p in problems)
    assert any("f_00001_keypoints.json" in p and "confidences zero" in p for p in problems)
    assert all("\n" not in p for p in problems)
