"""Accuracy and cost of the multi-hypothesis fit: evaluation set, hard poses, K, rtol, time.

Body PA-MPJPE (mm, similarity-aligned on the 22 body joints) of `jsmplx.fit` in float32 with the
demo VPoser, on

- the fixed synthetic evaluation set (seed 0), exact and noisy 2D;
- a hard-pose subset built here: deep squat, kneeling, sitting, crossed arms, crossed legs and a
  side view (walk turned 90°), each at f = 5000 px and f = 1000 px, exact 2D, 640×640;
- with ``--everyday``, instead: the eight everyday poses that issue 12 measured on (arms down,
  wave, walk, deep squat, reach, head turn, kick, think), rebuilt from their names, at
  1000×1000 px and f = 5000 px, exact and noisy 2D;

with the defaults (collision on), then with the collision term off against the number of
hypotheses K and the stop tolerance rtol. The baseline in the same tables is the mean pose (no
fit). Time per person of a compiled ``fit`` call at B persons, with and without collision,
after a warm-up call (so without compilation), with the load average of the machine.

    python -m benchmarks.hypotheses [--quick] [--frames 12] [--ks 1,4,8] [--rtols 1e-5,1e-6]
                                    [--default-rtols 5e-3] [--vposer CKPT]
                                    [--time-batch 64] [--no-write]
    python -m benchmarks.hypotheses --everyday
    python -m benchmarks.hypotheses --time-only --devices 2 \
                                    --baseline-option pipeline_stages=false --rounds 3
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time
from typing import Any

import jax.numpy as jnp
import numpy as np
from scipy.spatial.transform import Rotation

import jsmplx
from jsmplx import evaluate, openpose

from ._common import append_results, command_line, fit_each_hypothesis
from .fit import demo_prior, eval_set, procedural_model

# joint index of the 21 body joints of the body pose (SMPL-X order, pelvis excluded)
_JOINTS = ("left_hip", "right_hip", "spine1", "left_knee", "right_knee", "spine2", "left_ankle",
           "right_ankle", "spine3", "left_foot", "right_foot", "neck", "left_collar",
           "right_collar", "head", "left_shoulder", "right_shoulder", "left_elbow",
           "right_elbow", "left_wrist", "right_wrist")  # fmt: skip

#: Hard poses: per-joint intrinsic ZYX Euler angles (degrees, x y z in each joint's frame),
#: the body's turn about the vertical (yaw) and its pitch, degrees.
HARD_POSES: dict[str, tuple[dict[str, tuple[float, float, float]], float, float]] = {
    "deep squat": ({"left_hip": (-110, -10, 25), "right_hip": (-110, 10, -25),
                    "left_knee": (130, 0, 0), "right_knee": (130, 0, 0), "spine1": (30, 0, 0),
                    "spine2": (10, 0, 0), "left_shoulder": (0, -75, -20),
                    "right_shoulder": (0, 75, 20)}, 20, 5),
    "kneeling": ({"left_hip": (-5, 0, 5), "right_hip": (-5, 0, -5), "left_knee": (100, 0, 0),
                  "right_knee": (100, 0, 0), "left_ankle": (40, 0, 0),
                  "right_ankle": (40, 0, 0), "left_shoulder": (0, 0, -70),
                  "right_shoulder": (0, 0, 70)}, -25, 0),
    "sitting": ({"left_hip": (-85, 0, 10), "right_hip": (-85, 0, -10),
                 "left_knee": (85, 0, 0), "right_knee": (95, 0, 0),
                 "left_shoulder": (0, -30, -60), "right_shoulder": (0, 30, 60),
                 "left_elbow": (0, -70, 0), "right_elbow": (0, 70, 0)}, 35, 0),
    "crossed arms": ({"left_shoulder": (0, -55, -55), "right_shoulder": (0, 55, 55),
                      "left_elbow": (0, -125, 0), "right_elbow": (0, 125, 0),
                      "neck": (10, 0, 0)}, -15, 0),
    "crossed legs": ({"left_hip": (-5, 0, -18), "right_hip": (5, 0, 18),
                      "left_shoulder": (0, 0, -70), "right_shoulder": (0, 0, 70),
                      "left_knee": (10, 0, 0)}, 10, 0),
    "side view (walk)": ({"left_hip": (-30, 0, 3), "right_hip": (20, 0, -3),
                          "right_knee": (40, 0, 0), "left_knee": (10, 0, 0),
                          "left_shoulder": (0, 30, -75), "right_shoulder": (0, -30, 75),
                          "left_elbow": (0, -30, 0), "right_elbow": (0, 30, 0)}, 90, 0),
}  # fmt: skip


#: The eight everyday poses of issue 12's measurement (arms down, wave, walk, deep squat, reach,
#: head turn, kick, think), in the same convention as :data:`HARD_POSES` (left-side frames as in
#: :mod:`jsmplx._posegen`: shoulder lowering -z and forward flexion -y on the left, +z / +y on
#: the right; elbow flexion -y left, +y right; hip flexion -x; knee flexion +x). They are a
#: reconstruction from the poses' names, not the issue's frames.
EVERYDAY_POSES: dict[str, tuple[dict[str, tuple[float, float, float]], float, float]] = {
    "arms down": ({"left_shoulder": (0, 0, -75), "right_shoulder": (0, 0, 75),
                   "left_elbow": (0, -10, 0), "right_elbow": (0, 10, 0)}, 0, 0),
    "wave": ({"left_shoulder": (0, 0, -75), "left_elbow": (0, -10, 0),
              "right_shoulder": (-90, 0, 10), "right_elbow": (0, 110, 0),
              "right_wrist": (0, 0, -10)}, 15, 0),
    "walk": ({"left_hip": (-25, 0, 3), "right_hip": (15, 0, -3), "right_knee": (35, 0, 0),
              "left_knee": (10, 0, 0), "left_shoulder": (0, 20, -75),
              "right_shoulder": (0, 20, 75), "left_elbow": (0, -25, 0),
              "right_elbow": (0, 30, 0)}, -30, 0),
    "deep squat": ({"left_hip": (-115, -5, 15), "right_hip": (-115, 5, -15),
                    "left_knee": (135, 0, 0), "right_knee": (135, 0, 0),
                    "left_ankle": (-20, 0, 0), "right_ankle": (-20, 0, 0),
                    "spine1": (25, 0, 0), "spine2": (10, 0, 0),
                    "left_shoulder": (0, -60, -50), "right_shoulder": (0, 60, 50),
                    "left_elbow": (0, -30, 0), "right_elbow": (0, 30, 0)}, 10, 0),
    "reach": ({"right_shoulder": (0, 70, -40), "right_elbow": (0, 10, 0),
               "left_shoulder": (0, 0, -70), "left_elbow": (0, -15, 0),
               "spine1": (0, 0, -8), "spine2": (0, 0, -6), "left_hip": (0, 0, 8)}, -20, 0),
    "head turn": ({"left_shoulder": (0, 0, -75), "right_shoulder": (0, 0, 75),
                   "left_elbow": (0, -15, 0), "right_elbow": (0, 15, 0),
                   "neck": (0, 35, 0), "head": (5, 20, 0)}, 20, 0),
    "kick": ({"right_hip": (-70, 0, -5), "right_knee": (20, 0, 0), "right_ankle": (20, 0, 0),
              "left_knee": (10, 0, 0), "spine1": (-8, 0, 0), "left_shoulder": (0, 10, -40),
              "right_shoulder": (0, 10, 40), "left_elbow": (0, -20, 0),
              "right_elbow": (0, 20, 0)}, -40, 0),
    "think": ({"right_shoulder": (0, 45, 60), "right_elbow": (0, 140, 0),
               "right_wrist": (0, 0, -30), "left_shoulder": (0, -35, -65),
               "left_elbow": (0, -100, 0), "neck": (15, 0, 0), "head": (10, 0, 0)}, 25, 0),
}  # fmt: skip


def hard_frames(
    model: Any,
    focals: tuple[float, ...] = (5000.0, 1000.0),
    poses: dict[str, tuple[dict[str, tuple[float, float, float]], float, float]] | None = None,
    size: int = 640,
) -> dict[str, Any]:
    """Exact 2D targets (118), image sizes, focal lengths, true body joints (22), true
    parameters with the camera shift, all true joints and vertices, and names of ``poses``
    (default :data:`HARD_POSES`) at each focal length, the body filling 70 % of the height of
    a ``size``-px square image."""
    jmap = openpose.model_joint_map("smplx")
    out: dict[str, list] = {"targets": [], "sizes": [], "focal": [], "joints": [], "names": [],
                            "params": [], "joints_all": [], "vertices": []}  # fmt: skip
    for f in focals:
        for name, (pose, yaw, pitch) in (HARD_POSES if poses is None else poses).items():
            euler = np.zeros((21, 3))
            for joint, xyz in pose.items():
                euler[_JOINTS.index(joint)] = xyz
            aa = Rotation.from_euler("ZYX", euler[:, ::-1], degrees=True).as_rotvec()
            rot = (Rotation.from_rotvec([np.pi, 0, 0]) * Rotation.from_euler("y", yaw, degrees=True)
                   * Rotation.from_euler("x", pitch, degrees=True))  # fmt: skip
            p = jsmplx.SMPLXParams(global_orient=jnp.asarray(rot.as_rotvec(), jnp.float32),
                                   body_pose=jnp.asarray(aa.reshape(63), jnp.float32))  # fmt: skip
            o = jsmplx.forward(model, p)
            j = np.asarray(o.joints, np.float64)
            shift = -0.5 * (j.max(0) + j.min(0)) + [0.0, 0.0, f * 1.7 / (0.7 * size)]
            j = j + shift
            c = size / 2.0
            x = jsmplx.project(jnp.asarray(j[np.maximum(jmap, 0)]), f, jnp.array([c, c]),
                               jnp.zeros(3))  # fmt: skip
            out["targets"].append(np.c_[np.asarray(x), (jmap >= 0).astype(float)])
            out["sizes"].append([float(size), float(size)])
            out["focal"].append(f)
            out["joints"].append(j[:22])
            out["joints_all"].append(j)
            out["vertices"].append(np.asarray(o.vertices, np.float64) + shift)
            out["params"].append((p, shift))
            out["names"].append(f"{name}, f {f:.0f}")
    return {k: (v if k in ("names", "params") else np.asarray(v)) for k, v in out.items()}


def _project_error(out: dict[str, Any], targets: np.ndarray, sizes: np.ndarray,
                   focal: np.ndarray) -> np.ndarray:  # fmt: skip
    """Median 2D body (BODY_25 targets) reprojection error per person, px."""
    jmap = openpose.model_joint_map("smplx")
    px = []
    for i in range(len(targets)):
        x = jsmplx.project(jnp.asarray(out["joints"][i][jmap]), focal[i],
                           jnp.asarray(sizes[i] / 2), jnp.zeros(3))  # fmt: skip
        r = np.linalg.norm(np.asarray(x) - targets[i, :, :2], axis=-1)[:25]
        seen = targets[i, :25, 2] > 0
        px.append(float(np.median(r[seen])))
    return np.asarray(px)


def run(model: Any, prior: Any, sets: dict[str, tuple], opts: Any) -> dict[str, Any]:
    """Fit every set with ``opts``; per set the per-frame errors (mm), reprojection (px),
    winners, capped-stage counts and the wall time (the first set's includes compilation)."""
    res = {}
    for name, (t, sizes, focal, gt) in sets.items():
        t0 = time.perf_counter()
        out = jsmplx.fit(model, t, sizes, prior=prior, focal_lengths=focal, options=opts)
        secs = time.perf_counter() - t0
        err = evaluate.pa_mpjpe(out["joints"][:, :22], gt) * 1000
        res[name] = dict(err=err, px=_project_error(out, t, sizes, focal), secs=secs,
                         hyp=out["hypothesis"], capped=out["stage_capped"].any(1),
                         steps=out["stage_steps"].mean(0))  # fmt: skip
        print(f"  {name}: mean {err.mean():.1f} median {np.median(err):.1f} max {err.max():.1f} "
              f"mm, {secs:.0f} s", flush=True)  # fmt: skip
    return res


def vposer_round_trip(model: Any, prior: Any, es: Any) -> np.ndarray:
    """Body PA-MPJPE (mm) per frame of ``decode(encode(θ))`` against the truth, for the true
    body poses ``θ`` of the evaluation set (true shape, orientation, face; hands at rest, which
    the 22 body joints do not depend on): the error that the prior alone puts on a pose."""
    import jax

    p = {k: jnp.asarray(v, jnp.float32) for k, v in es.params.items()}
    z, _ = jsmplx.vposer.encode(prior.vposer, p["body_pose"].reshape(-1, 63))
    aa, _ = jsmplx.vposer.decode(prior.vposer, z)
    params = jsmplx.SMPLXParams(betas=p["betas"], expression=p["expression"],
                                global_orient=p["global_orient"], body_pose=aa.reshape(-1, 63),
                                jaw_pose=p["jaw_pose"], leye_pose=p["leye_pose"],
                                reye_pose=p["reye_pose"])  # fmt: skip
    joints = jax.vmap(lambda q: jsmplx.forward(model, q).joints[:22])(params)
    return evaluate.pa_mpjpe(np.asarray(joints), es.joints[:, :22]) * 1000


def _cells(r: dict[str, Any]) -> str:
    e = r["err"]
    return f"{e.mean():.1f} / {np.median(e):.1f} / {e.max():.1f}"


def time_per_person(model: Any, prior: Any, es: Any, b: int, opts: Any) -> float:
    """Seconds per person of a compiled ``fit`` of ``b`` persons (exact 2D of the evaluation
    set tiled to ``b``; a warm-up call on one chunk first)."""
    idx = np.arange(b) % len(es)
    t, sizes, focal = es.targets_exact[idx], es.image_sizes[idx], es.focal_lengths[idx]
    kw = dict(prior=prior, options=opts)
    jsmplx.fit(model, t[: opts.chunk], sizes[: opts.chunk], focal_lengths=focal[: opts.chunk], **kw)
    t0 = time.perf_counter()
    jsmplx.fit(model, t, sizes, focal_lengths=focal, **kw)
    return (time.perf_counter() - t0) / b


def _option_value(text: str) -> tuple[str, Any]:
    """``NAME=VALUE`` of a :class:`jsmplx.FitOptions` field (VALUE: true/false, an int, a float
    or none)."""
    name, _, raw = text.partition("=")
    if name not in {f.name for f in dataclasses.fields(jsmplx.FitOptions)}:
        raise SystemExit(f"--baseline-option: {name!r} is not a FitOptions field")
    low = raw.strip().lower()
    if low in ("true", "false"):
        return name, low == "true"
    if low == "none":
        return name, None
    try:
        return name, int(raw)
    except ValueError:
        return name, float(raw)


def _time_only(tb: int, d: Any, record: bool, devices: str, baseline: str | None = None,
               rounds: int = 1) -> None:  # fmt: skip
    """Seconds per person of the default ``fit`` with and without collision (the
    ``time_per_person`` of the full run), with the load average. ``devices``: comma-separated
    XLA:CPU host-device counts, each timed in its own process in this run (``jsmplx fit``
    splits the CPU into :func:`jsmplx.cpu_device_count` devices; 1 is the baseline).
    ``baseline``: ``NAME=VALUE`` of a ``FitOptions`` field; the defaults with collision are
    then also timed with that one change, alternating with the defaults for ``rounds``
    rounds in the same process (best of each)."""
    import json
    import subprocess
    import sys

    load0 = os.getloadavg()
    rows = []
    for n in [int(x) for x in devices.split(",") if x]:
        env = dict(os.environ)
        env.pop("XLA_FLAGS", None)
        cmd = [sys.executable, "-m", "benchmarks.hypotheses", "--time-child", str(n),
               "--time-batch", str(tb), "--rounds", str(rounds)]  # fmt: skip
        if baseline:
            cmd += ["--baseline-option", baseline]
        out = subprocess.run(cmd, env=env, check=True, capture_output=True, text=True).stdout
        rows.append(json.loads(out.strip().splitlines()[-1]))
        print(rows[-1], flush=True)
    load1 = os.getloadavg()
    if baseline:
        table = ["| XLA:CPU host devices | s / person, collision (defaults) | s / person, "
                 f"collision, `{baseline}` (baseline) | defaults / baseline | s / person, "
                 "no collision |", "|---:|---:|---:|---:|---:|"]  # fmt: skip
        table += [f"| {r['devices']} | {r['on']:.3f} | {r['base']:.3f} | "
                  f"{r['on'] / r['base']:.2f} | {r['off']:.3f} |" for r in rows]  # fmt: skip
        runs = ", ".join(f"{k}: " + " / ".join(f"{x:.3f}" for x in v)
                         for k, v in rows[-1]["rounds"].items())  # fmt: skip
        extra = (f" Defaults and baseline alternated for {rounds} round(s) in one process per "
                 f"device count, best of each shown (last process, every round: {runs}).")
    else:
        table = ["| XLA:CPU host devices | s / person, collision | s / person, no collision |",
                 "|---:|---:|---:|"]  # fmt: skip
        table += [f"| {r['devices']} | {r['on']:.3f} | {r['off']:.3f} |" for r in rows]
        extra = ""
    text = (f"Time per person of a compiled `jsmplx.fit` with the default options ({d.hypotheses}"
            f" hypotheses, best {d.keep} kept after stage {d.prune_after}, {d.chunk} person(s) "
            f"per compiled call and device) at B = {tb}, exact 2D of the evaluation set tiled, "
            "each device count in its own process of this run (`jax_num_cpu_devices`; 1 is the "
            "baseline, the default of `jsmplx fit` is `jsmplx.cpu_device_count()` = "
            f"{jsmplx.cpu_device_count()} here). With one person per call and device the batch "
            "size only sets the number of calls. Load average (1/5/15 min) before "
            f"{load0[0]:.1f} / {load0[1]:.1f} / {load0[2]:.1f}, after {load1[0]:.1f} / "
            f"{load1[1]:.1f} / {load1[2]:.1f}.{extra}\n\n" + "\n".join(table))  # fmt: skip
    print(text)
    if record:
        append_results("Hypotheses: time per person (time only)", text,
                       command_line("hypotheses"))


def _time_child(n: int, tb: int, d: Any, baseline: str | None = None, rounds: int = 1) -> None:
    import json

    import jax

    jax.config.update("jax_num_cpu_devices", n)
    model, prior, es = procedural_model(), demo_prior(), eval_set(8)
    assert jax.local_device_count() == n
    if baseline is None:
        t_on = time_per_person(model, prior, es, tb, d)
        t_off = time_per_person(model, prior, es, tb, jsmplx.FitOptions(use_collision=False))
        print(json.dumps({"devices": n, "on": t_on, "off": t_off}))
        return
    name, value = _option_value(baseline)
    base = dataclasses.replace(d, **{name: value})
    times: dict[str, list[float]] = {"defaults": [], "baseline": []}
    for _ in range(rounds):
        times["defaults"].append(time_per_person(model, prior, es, tb, d))
        times["baseline"].append(time_per_person(model, prior, es, tb, base))
    t_off = time_per_person(model, prior, es, tb, jsmplx.FitOptions(use_collision=False))
    print(json.dumps({"devices": n, "on": min(times["defaults"]), "base": min(times["baseline"]),
                      "off": t_off, "rounds": times}))  # fmt: skip


def rows_experiment(model: Any, prior: Any, sets: dict[str, tuple], k: int, opts: Any) -> str:
    """Every one of the first ``k`` hypotheses of every frame as its own row (``fit_rows``, no
    search, collision off); then, offline, the search of every (K, M, pruning stage): prune to
    the M lowest losses after that stage, the lowest final loss wins; two-level searches
    ``M1 → M2`` keep the M1 lowest after stage 1, then the M2 lowest of those after stage 3.
    Rows are independent, so this equals running each search (up to round-off). Also reports
    the share of rows that ended each stage on its cap and the mean iterations per stage.
    Returns a markdown table."""
    problem = jsmplx.make_problem(model, prior)
    errs, losses, capped, steps = [], [], [], []
    for t, sizes, focal, gt in sets.values():
        err, res = fit_each_hypothesis(problem, t, sizes, focal, gt, k, opts)
        errs.append(err)
        losses.append(np.asarray(res.stage_losses).reshape(len(t), k, -1))
        capped.append(np.asarray(res.stage_capped).reshape(len(t) * k, -1))
        steps.append(np.asarray(res.stage_steps).reshape(len(t) * k, -1))
    lines = ["| K | kept M | pruned after | " + " | ".join(sets) + " |",
             "|---|---|---|" + "---|" * len(sets)]  # fmt: skip
    for kk in sorted({x for x in (1, 4, 8, k) if x <= k}):  # never more than were fitted
        for m, j in [(kk, None)] + [(m, j) for j in (1, 3) for m in (1, 2) if m < kk]:
            cells = []
            for e, sl in zip(errs, losses, strict=True):
                at = sl[:, :kk, -1 if j is None else j]
                sel = np.argsort(at, 1, kind="stable")[:, :m]
                win = np.take_along_axis(sel, np.argmin(np.take_along_axis(
                    sl[:, :kk, -1], sel, 1), 1)[:, None], 1)[:, 0]  # fmt: skip
                x = e[np.arange(len(e)), win]
                cells.append(f"{x.mean():.1f} / {np.median(x):.1f} / {x.max():.1f}")
            where = "–" if j is None else f"stage {j}"
            lines.append(f"| {kk} | {m} | {where} | " + " | ".join(cells) + " |")
        for m1, m2 in [(m1, m2) for m1, m2 in ((4, 2), (3, 2), (4, 1)) if m1 < kk]:
            cells = []
            for e, sl in zip(errs, losses, strict=True):
                sel1 = np.argsort(sl[:, :kk, 1], 1, kind="stable")[:, :m1]
                sel = np.take_along_axis(sel1, np.argsort(np.take_along_axis(
                    sl[:, :kk, 3], sel1, 1), 1, kind="stable")[:, :m2], 1)  # fmt: skip
                win = np.take_along_axis(sel, np.argmin(np.take_along_axis(
                    sl[:, :kk, -1], sel, 1), 1)[:, None], 1)[:, 0]  # fmt: skip
                x = e[np.arange(len(e)), win]
                cells.append(f"{x.mean():.1f} / {np.median(x):.1f} / {x.max():.1f}")
            lines.append(f"| {kk} | {m1} → {m2} | stages 1, 3 | " + " | ".join(cells) + " |")
        print(lines[-1], flush=True)
    oracle = " | ".join(f"{e.min(1).mean():.1f}" for e in errs)
    lines.append(f"| {k}, best row by ground truth (oracle) | – | – | {oracle} |")
    cap, it = np.concatenate(capped).mean(0), np.concatenate(steps).mean(0)
    lines.append("")
    lines.append("Share of rows whose stage ended on its cap (camera, stages 1–5): "
                 + " ".join(f"{x:.2f}" for x in cap) + "; mean iterations per stage: "
                 + " ".join(f"{x:.0f}" for x in it) + ".")  # fmt: skip
    return "\n".join(lines)


def everyday_frames(model: jsmplx.SMPLXModel) -> tuple[dict, np.ndarray]:
    """The eight :data:`EVERYDAY_POSES` at 1000 x 1000 px and f = 5000 px (:func:`hard_frames`)
    and their noisy targets: 3 px noise, 10 % of the points dropped, no outliers, seed 0."""
    ev = hard_frames(model, (5000.0,), EVERYDAY_POSES, 1000)
    noise = jsmplx.NoiseOptions(pixel_sigma=3.0, drop=0.1, wrong=0.0)
    return ev, jsmplx.corrupt_targets(ev["targets"], noise, np.random.default_rng(0))


def everyday(argv: list[str] | None, record: bool) -> None:
    """Issue 12's own measurement, reconstructed: the eight :data:`EVERYDAY_POSES` at
    1000 x 1000 px and f = 5000 px, exact 2D and with 3 px noise and 10 % of the points
    dropped (no outliers), fitted with the defaults and with the collision term off; the mean
    pose as the baseline. Per-pose errors, the summary the targets are stated in, and the
    median body reprojection error."""
    t_start = time.perf_counter()
    model, prior = procedural_model(), demo_prior()
    ev, noisy = everyday_frames(model)
    sets = {
        "exact 2D": (ev["targets"], ev["sizes"], ev["focal"], ev["joints"]),
        "noisy 2D": (noisy, ev["sizes"], ev["focal"], ev["joints"]),
    }
    rest = np.asarray(jsmplx.forward(model, jsmplx.SMPLXParams()).joints)[:22]
    base = evaluate.pa_mpjpe(np.broadcast_to(rest, ev["joints"].shape), ev["joints"]) * 1000
    d = jsmplx.FitOptions()
    runs = {}
    for label, opts in (("defaults", d), ("collision off", jsmplx.FitOptions(use_collision=False))):
        print(label, flush=True)
        runs[label] = run(model, prior, sets, opts)
    head = ["| set | mean pose: mean / median / max | " + " | ".join(
        f"jsmplx {k}: mean / median / max" for k in runs) + " | median reprojection, "
        + " / ".join(runs) + " (px) |", "|---|---|" + "---|" * len(runs) + "---|"]  # fmt: skip
    for name in sets:
        cells = " | ".join(_cells(r[name]) for r in runs.values())
        px = " / ".join(f"{np.median(r[name]['px']):.2f}" for r in runs.values())
        head.append(f"| {name} | {base.mean():.1f} / {np.median(base):.1f} / {base.max():.1f} "
                    f"| {cells} | {px} |")  # fmt: skip
    per = ["| pose | mean pose | " + " | ".join(f"{k}, {s}" for k in runs for s in sets)
           + " | winning hypothesis (defaults, exact) |",
           "|---|---|" + "---|" * (len(runs) * len(sets)) + "---|"]  # fmt: skip
    for i, name in enumerate(ev["names"]):
        cells = " | ".join(f"{runs[k][s]['err'][i]:.1f}" for k in runs for s in sets)
        hyp = jsmplx.HYPOTHESES[int(runs["defaults"]["exact 2D"]["hyp"][i])][0]
        per.append(f"| {name.split(',')[0]} | {base[i]:.0f} | {cells} | {hyp} |")
    load = os.getloadavg()
    body = (
        "The eight poses that issue 12 names (arms down, wave, walk, deep squat, reach, head "
        "turn, kick, think), rebuilt from their names in `benchmarks/hypotheses.py` "
        "(`EVERYDAY_POSES`; not the issue's own frames), procedural body, demo VPoser, "
        "float32, 1000 x 1000 px, f = 5000 px; exact 2D, then 3 px noise with 10 % of the "
        "points dropped (no outliers, seed 0). Body PA-MPJPE in mm (22 body joints); the mean "
        "pose (no fit) is the baseline. Issue 12's targets: exact mean <= 25, median <= 20, no "
        "frame above 60 mm; noisy mean <= 35 mm; exact median reprojection <= 2 px.\n\n"
        + "\n".join(head) + "\n\nPer pose (mm):\n\n" + "\n".join(per)
        + f"\n\nLoad average at the end {load[0]:.1f} / {load[1]:.1f} / {load[2]:.1f}; wall "
        f"time {time.perf_counter() - t_start:.0f} s."
    )
    print(body)
    if record:
        append_results("Hypotheses: issue 12's eight everyday poses", body,
                       command_line("hypotheses", argv))


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--quick", action="store_true",
                    help="4 evaluation frames, the f = 5000 hard poses, K = 1 and the default, "
                    "B = 8 timing")  # fmt: skip
    ap.add_argument("--frames", type=int, default=12)
    ap.add_argument("--ks", default="1,4,8")
    ap.add_argument("--rtols", default="1e-5")
    ap.add_argument("--time-batch", type=int, default=64)
    ap.add_argument("--default-rtols", default="",
                    help="also fit the defaults (collision on) at these stopping tolerances, "
                    "comma-separated")  # fmt: skip
    ap.add_argument("--vposer", default=None,
                    help="a VPoser checkpoint instead of the demo prior")  # fmt: skip
    ap.add_argument("--rows", type=int, default=0, metavar="K",
                    help="instead: the row experiment (every one of K hypotheses fitted as a row, "
                    "collision off, every search evaluated offline)")  # fmt: skip
    ap.add_argument(
        "--cap", type=int, default=None, help="--rows: cap per stage (rtol: the first of --rtols)"
    )
    ap.add_argument("--no-write", action="store_true")
    ap.add_argument("--time-only", action="store_true",
                    help="only the time per person with the defaults, with and without "
                         "collision, at --time-batch persons")
    ap.add_argument("--devices", default=None,
                    help="--time-only: host-device counts to time, comma-separated (default: "
                    "1 and jsmplx.cpu_device_count())")
    ap.add_argument("--baseline-option", default=None, metavar="NAME=VALUE",
                    help="--time-only: also time the defaults with this one FitOptions change "
                    "(e.g. pipeline_stages=false), alternating in the same process")  # fmt: skip
    ap.add_argument("--rounds", type=int, default=1,
                    help="--time-only with --baseline-option: alternated rounds (best of each)")
    ap.add_argument("--time-child", type=int, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--everyday", action="store_true",
                    help="instead: issue 12's eight everyday poses (1000 px, f = 5000), exact "
                    "and noisy, defaults and collision off")  # fmt: skip
    args = ap.parse_args(argv)
    d = jsmplx.FitOptions()
    ks = [int(k) for k in args.ks.split(",") if k]
    rtols = [float(r) for r in args.rtols.split(",") if r]
    default_rtols = [float(r) for r in args.default_rtols.split(",") if r]
    n, tb = args.frames, args.time_batch
    if args.everyday:
        everyday(argv, not args.no_write)
        return
    if args.time_child is not None:
        _time_child(args.time_child, tb, d, args.baseline_option, args.rounds)
        return
    if args.time_only:
        devices = args.devices or ",".join(sorted({"1", str(jsmplx.cpu_device_count())}))
        _time_only(tb, d, not args.no_write, devices, args.baseline_option, args.rounds)
        return
    if args.quick:
        n, ks, rtols, tb = 4, [1, d.hypotheses], [], 8
    t_start = time.perf_counter()
    prior_name = "demo VPoser" if args.vposer is None else f"VPoser `{args.vposer}`"
    model = procedural_model()
    prior = demo_prior() if args.vposer is None else jsmplx.BodyPrior(
        kind="vposer", vposer=jsmplx.vposer.load(args.vposer))  # fmt: skip
    es = eval_set(n)
    trip = vposer_round_trip(model, prior, es)
    print(f"VPoser round trip of the evaluation poses: {trip.mean():.1f} mm", flush=True)
    hard = hard_frames(model, (5000.0,) if args.quick else (5000.0, 1000.0))
    gt = es.joints[:, :22]
    sets = {
        "evaluation set, exact 2D": (es.targets_exact, es.image_sizes, es.focal_lengths, gt),
        "evaluation set, noisy 2D": (es.targets_noisy, es.image_sizes, es.focal_lengths, gt),
        "hard poses, exact 2D": (hard["targets"], hard["sizes"], hard["focal"], hard["joints"]),
    }
    if args.rows:
        kw = {} if args.cap is None else {"max_iters": args.cap}
        opts = jsmplx.FitOptions(use_collision=False, rtol=rtols[0] if rtols else d.rtol, **kw)
        exact = {k: v for k, v in sets.items() if "noisy" not in k}
        table = rows_experiment(model, prior, exact, args.rows, opts)
        body = (f"Every hypothesis of every frame as a row (`fit_rows`, collision off, rtol "
                f"{opts.rtol:g} over {opts.window} iterations, cap {opts.max_iters} per stage); "
                f"evaluation set {n} frames (seed 0), hard poses {len(hard['names'])} frames, "
                "exact 2D. Each search: prune to the M lowest losses after the given stage, "
                "the lowest final loss wins; body PA-MPJPE mean / median / max (mm).\n\n"
                + table)  # fmt: skip
        print(body)
        if not args.no_write:
            append_results("Hypotheses: which search (row experiment)", body,
                           command_line("hypotheses", argv))  # fmt: skip
        return
    rest = np.asarray(jsmplx.forward(model, jsmplx.SMPLXParams()).joints)[:22]
    base = {k: evaluate.pa_mpjpe(np.broadcast_to(rest, v[3].shape), v[3]) * 1000
            for k, v in sets.items()}  # fmt: skip

    print("defaults (collision on)", flush=True)
    default = run(model, prior, sets, d)
    lines = ["| set | mean pose (baseline): mean / median / max | jsmplx defaults: mean / "
             "median / max | median reprojection (px) | persons with a capped stage |",
             "|---|---|---|---|---|"]  # fmt: skip
    for k, r in default.items():
        b = base[k]
        lines.append(f"| {k} | {b.mean():.1f} / {np.median(b):.1f} / {b.max():.1f} | "
                     f"{_cells(r)} | {np.median(r['px']):.2f} | "
                     f"{int(r['capped'].sum())} of {len(r['err'])} |")  # fmt: skip
    for rt in default_rtols:  # the defaults (collision on) at other stopping tolerances
        print(f"defaults (collision on), rtol {rt:g}", flush=True)
        for k, r in run(model, prior, sets, dataclasses.replace(d, rtol=rt)).items():
            lines.append(f"| {k}, rtol {rt:g} | – | {_cells(r)} | {np.median(r['px']):.2f} | "
                         f"{int(r['capped'].sum())} of {len(r['err'])} |")  # fmt: skip
    per_frame = ["| hard pose | mean pose | defaults | winning hypothesis |", "|---|---|---|---|"]
    r = default["hard poses, exact 2D"]
    for i, name in enumerate(hard["names"]):
        per_frame.append(f"| {name} | {base['hard poses, exact 2D'][i]:.0f} | {r['err'][i]:.1f} | "
                         f"{jsmplx.HYPOTHESES[int(r['hyp'][i])][0]} |")  # fmt: skip

    sweep = ["| collision off | " + " | ".join(sets) + " | s / person (this run, B = "
             f"{n}) |", "|---|" + "---|" * (len(sets) + 1)]  # fmt: skip
    configs = [(f"K = {k}" + (" (default)" if k == d.hypotheses else ""),
                jsmplx.FitOptions(use_collision=False, hypotheses=k, keep=min(d.keep, k)))
               for k in ks]  # fmt: skip
    configs += [(f"K = {d.hypotheses}, rtol = {r:g}",
                 jsmplx.FitOptions(use_collision=False, rtol=r)) for r in rtols]  # fmt: skip
    for label, opts in configs:
        print(label, flush=True)
        rr = run(model, prior, sets, opts)
        secs = rr["evaluation set, noisy 2D"]["secs"] / n  # compiled by the exact set's call
        sweep.append(f"| {label} | " + " | ".join(_cells(x) for x in rr.values())
                     + f" | {secs:.2f} |")  # fmt: skip

    print(f"time at B = {tb}", flush=True)
    t_on = time_per_person(model, prior, es, tb, d)
    t_off = time_per_person(model, prior, es, tb, jsmplx.FitOptions(use_collision=False))
    load = os.getloadavg()
    elapsed = time.perf_counter() - t_start
    body = (
        f"Procedural body, float32, {prior_name}. Evaluation set: {n} frames (seed 0; focal "
        f"lengths {sorted(set(es.focal_lengths.tolist()))} px); hard poses: "
        f"{len(hard['names'])} frames built by `benchmarks/hypotheses.py`. Defaults: "
        f"K = {d.hypotheses} hypotheses, the best {d.keep} kept after stage {d.prune_after}, "
        f"rtol {d.rtol:g} over {d.window} iterations, caps {d.max_iters} / "
        f"{d.collision_iters} (collision stages) / {d.camera_iters} (camera), chunks of "
        f"{d.chunk} persons. Body PA-MPJPE in mm, mean / median / max over the frames; the "
        "mean pose (no fit) is the baseline. The prior's own reconstruction of the evaluation "
        "poses, decode(encode(true body pose)) with the true shape and orientation, is "
        f"{trip.mean():.1f} / {np.median(trip):.1f} / {trip.max():.1f} mm: a fit that must "
        "express its pose through the decoder starts from that.\n\n"
        + "\n".join(lines)
        + "\n\nPer hard pose (mm):\n\n"
        + "\n".join(per_frame)
        + "\n\nCollision off, against K and rtol (mean / median / max, mm):\n\n"
        + "\n".join(sweep)
        + f"\n\nTime per person of a compiled `jsmplx.fit` at B = {tb} (exact 2D of the "
        f"evaluation set, tiled): {t_on:.3f} s with collision, {t_off:.3f} s without. Load "
        f"average during the run {load[0]:.1f} / {load[1]:.1f} / {load[2]:.1f} on "
        f"{os.cpu_count()} cores (other jobs shared the CPU: timings are upper bounds).\n\n"
        f"Wall time of this benchmark: {elapsed:.0f} s."
    )
    print(body)
    if not args.no_write:
        append_results("Hypotheses: accuracy against K and rtol, hard poses, time per person",
                       body, command_line("hypotheses", argv))  # fmt: skip


if __name__ == "__main__":
    main()
