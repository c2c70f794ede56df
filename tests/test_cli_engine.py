"""End to end through the command line with the real SMPLify-X engine (subprocesses: float32
without x64, as users run it).

One set-up (:func:`runs`) is shared by every test here, to pay for one compilation: two
synthetic frames of the procedural body, the second with two people side by side, fitted at
small settings (3 iterations per stage, no collision, batch size 2, so two batches) into a fresh
compile cache, then re-run five times:

1. ``demo`` on the prepared data folder (it fits what is there): compiles, fills the cache;
2. ``fit`` with the same settings: resumes, fits nothing;
3. one keypoint file edited: refits exactly that frame, from the persistent compile cache;
4. ``--focal-length`` changed, Ctrl-C (a real SIGINT) once the first batch is written, while
   the second batch is in its compiled call: exit 130, completed persons intact;
5. the same command again: refits the rest.

The fake-engine tests in test_cli.py cover the bad-input corpus, write interrupts and the
other fingerprint parts (model file, checkpoint, image size, old markers).
"""

from __future__ import annotations

import json
import os
import pathlib
import pickle
import re
import signal
import subprocess
import sys
import time
from typing import Any

import numpy as np
import pytest
import trimesh
from PIL import Image
from test_cli import terminal_sigint

import jsmplx
from jsmplx import _write

ROOT = pathlib.Path(__file__).resolve().parents[1]
SMALL = ["--maxiters", "20", "--no-collision", "--batch-size", "2", "--no-progress"]
PERSONS = [("demo_00000", 0), ("demo_00001", 0), ("demo_00001", 1)]  # batches: 2 + 1 (padded)
# the fit program, as the command line runs it: deserialised from $JSMPLX_CACHE/export
# (jsmplx._export), so JAX compiles (or loads from its cache) the call of the exported program
PROGRAM = "call_exported"
HIT = f"Persistent compilation cache hit for 'jit_{PROGRAM}'"
COMPILED = f"Finished XLA compilation of jit({PROGRAM})"  # logged for a cache hit too


def _compile_s(log: str) -> float:
    """Seconds JAX spent getting the fit program (an XLA compilation or a cache load)."""
    (sec,) = re.findall(rf"Finished XLA compilation of jit\({PROGRAM}\) in ([0-9.]+) sec", log)
    return float(sec)


def _private_cache(tmp_path: pathlib.Path) -> dict[str, str]:
    """Environment whose $JSMPLX_CACHE is a fresh folder sharing the generated models; JAX
    logs its compilations and persistent-cache hits (``JAX_LOG_COMPILES``)."""
    from jsmplx import synthetic

    synthetic.model_path()  # generated once per machine
    cache = tmp_path / "cache"
    cache.mkdir()
    (cache / "models").symlink_to(synthetic.cache_dir(), target_is_directory=True)
    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    env["JSMPLX_CACHE"] = str(cache)
    env["JAX_LOG_COMPILES"] = "1"
    return env


def _write_frames(data: pathlib.Path) -> None:
    """Two frames of two people side by side (exact keypoints, ground truth per person as
    ``jsmplx evaluate`` reads it); the first frame keeps only its first person."""
    from jsmplx import synthetic

    frames = synthetic.make_frames(2, 3, persons=2, prefix="demo_")
    synthetic.write_frames(frames, data)
    for fr in frames:
        folder = data / "ground_truth" / fr.name
        folder.mkdir(parents=True)
        for p in range(2):
            gt = fr.ground_truth
            np.savez(folder / f"{p:03d}.npz", joints_3d=gt["joints"][p, :127],
                     vertices=gt["vertices"][p])  # fmt: skip
    kp = data / "keypoints" / "demo_00000_keypoints.json"
    content = json.loads(kp.read_text())
    content["people"] = content["people"][:1]
    kp.write_text(json.dumps(content))
    (data / "ground_truth" / "demo_00000" / "001.npz").unlink()


def _jsmplx(args: list[str], env: dict[str, str], log: pathlib.Path) -> subprocess.Popen[bytes]:
    cmd = [sys.executable, "-m", "jsmplx", *args]
    with open(log, "wb") as fh:  # a file, not a pipe: the compile log is long
        return subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=fh, stderr=subprocess.STDOUT)


def _run(args: list[str], env: dict[str, str], out: pathlib.Path, name: str) -> dict[str, Any]:
    log = out.parent / f"{name}.log"
    proc = _jsmplx(args, env, log)
    code = proc.wait(timeout=900)
    return _record(code, log, out)


def _record(code: int, log: pathlib.Path, out: pathlib.Path) -> dict[str, Any]:
    pkl = {p: _write.person_paths(out, *p)["pkl"] for p in PERSONS}
    return {
        "code": code,
        "log": log.read_text(errors="replace"),
        "summary": json.loads((out / "summary.json").read_text()),
        "mtime": {p: f.stat().st_mtime_ns for p, f in pkl.items() if f.exists()},
        "results": {p: _load(f) for p, f in pkl.items() if f.exists()},
        "marker": {p: _write.read_done_marker(out, *p) for p in PERSONS},
        "tmp": list(_write.tmp_files(out)),
    }


def _load(path: pathlib.Path) -> dict[str, Any]:
    with open(path, "rb") as f:
        return pickle.load(f)  # plain pickle: no jsmplx classes inside


def _cache_entries(env: dict[str, str]) -> set[str]:
    """Compiled programs and serialised fit programs in the private cache."""
    root = pathlib.Path(env["JSMPLX_CACHE"])
    return {p.name for p in (root / "xla").iterdir()} | {
        f"export/{p.name}" for p in (root / "export").iterdir()}  # fmt: skip


def _interrupt_after_first_batch(
    args: list[str], env: dict[str, str], out: pathlib.Path
) -> dict[str, Any]:
    """Start a run with ``--log-batches``, send SIGINT as soon as its log says that the second
    batch's fit started (the message goes out right before the fit), wait for the exit. The
    first batch is then being written on the writer thread; the interrupt stops the fitting at
    once and the first batch's persons are still written (checked by the caller). SMALL's 20
    iterations per stage keep the fit much longer than the 5 ms polling."""
    log = out.parent / "interrupted.log"
    proc = _jsmplx([*args, "--log-batches"], env, log)
    deadline = time.monotonic() + 900
    while time.monotonic() < deadline and proc.poll() is None:
        if "batch 2: fitting" in log.read_text(errors="replace"):
            proc.send_signal(signal.SIGINT)
            break
        time.sleep(0.005)
    code = proc.wait(timeout=900)
    return _record(code, log, out)


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    root = tmp_path_factory.mktemp("engine")
    env = _private_cache(root)
    out = root / "demo"
    data = out / "data"
    _write_frames(data)
    fit = ["fit", "--data_folder", str(data), "--output_folder", str(out), *SMALL]
    rec: dict[str, Any] = {"out": out, "data": data}
    rec["first"] = _run(["demo", "--frames", "2", "--output-folder", str(out), *SMALL], env,
                        out, "first")  # fmt: skip
    rec["entries_first"] = _cache_entries(env)
    rec["again"] = _run(fit, env, out, "again")
    kp = data / "keypoints" / "demo_00000_keypoints.json"
    content = json.loads(kp.read_text())
    content["people"][0]["pose_keypoints_2d"][0] += 4.0  # nose 4 px to the right
    kp.write_text(json.dumps(content))
    rec["edited"] = _run(fit, env, out, "edited")
    rec["entries_edited"] = _cache_entries(env)
    focal = [*fit, "--focal-length", "4000"]
    with terminal_sigint():
        rec["interrupted"] = _interrupt_after_first_batch(focal, env, out)
    rec["resumed"] = _run(focal, env, out, "resumed")
    rec["entries_resumed"] = _cache_entries(env)
    return rec


def test_demo_command_fits_every_person(runs: dict[str, Any]) -> None:
    first, out = runs["first"], runs["out"]
    assert first["code"] == 0, first["log"][-3000:]
    report = json.loads((out / "report.json").read_text())
    assert report["persons_fitted"] == 3 and report["failures"] == 0
    assert np.isfinite(report["accuracy_mm"]["pa_mpjpe_body_mm"])
    assert first["summary"]["persons"]["refit_changed"] == {
        "inputs": 0, "settings": 0, "unrecorded": 0}  # fmt: skip
    # the engine reports collision-buffer overflows (none: these fits have no collision term)
    assert first["summary"]["fit"]["persons_with_collision_overflow"] == 0
    # the command line splits the CPU into host devices (one person fitted on each at once)
    devices = first["summary"]["devices"]
    if "xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):
        assert devices == {"platform": "cpu", "local_devices": jsmplx.cpu_device_count()}
    for stem, person in PERSONS:
        res = _load(_write.person_paths(out, stem, person)["pkl"])
        for key in ("camera_rotation", "camera_translation", "betas", "global_orient",
                    "left_hand_pose", "right_hand_pose", "jaw_pose", "leye_pose", "reye_pose",
                    "expression", "body_pose", "body_pose_aa", "full_pose", "joints_3d",
                    "focal_length", "loss", "gender"):  # fmt: skip
            assert key in res, key
        assert np.asarray(res["body_pose"]).size == 32
        assert res["collision_overflow"] is False
        assert np.asarray(res["body_pose_aa"]).size == 63
        mesh = trimesh.load(out / "meshes" / stem / f"{person:03d}.obj", process=False)
        assert mesh.vertices.shape[0] > 10000
        img = Image.open(runs["data"] / "images" / f"{stem}.png")
        overlay = Image.open(out / "images" / stem / f"{person:03d}" / "output.png")
        assert overlay.size == img.size


def test_multi_person_frame_fits_each_person_to_its_own_keypoints(runs: dict[str, Any]) -> None:
    data = runs["data"]
    people = json.loads((data / "keypoints" / "demo_00001_keypoints.json").read_text())["people"]
    fits = [runs["first"]["results"]["demo_00001", p] for p in range(2)]
    err = np.zeros((2, 2))  # err[fit, keypoints of person]: mean body reprojection error, px
    for p, res in enumerate(fits):
        pose = np.asarray(people[p]["pose_keypoints_2d"]).reshape(25, 3)
        np.testing.assert_allclose(res["keypoints_2d"][:25], pose, atol=1e-3)  # its own input
        for q in range(2):
            kp = fits[q]["keypoints_2d"][:25]
            seen = kp[:, 2] > 0
            err[p, q] = np.linalg.norm(res["joints_2d"][:25][seen] - kp[seen, :2], axis=1).mean()
    # measured (3 iterations per stage): own 10.3 / 14.0 px, the other person's 309 / 319 px
    assert err[0, 0] < 21.0 and err[1, 1] < 21.0, err
    assert err[0, 1] > 205.0 and err[1, 0] > 205.0, err


def test_rerun_with_the_same_inputs_and_settings_fits_nothing(runs: dict[str, Any]) -> None:
    again = runs["again"]
    assert again["code"] == 0, again["log"][-3000:]
    persons = again["summary"]["persons"]
    assert persons["skipped_existing"] == 3 and persons["fitted"] == 0
    assert persons["refit_changed"] == {"inputs": 0, "settings": 0, "unrecorded": 0}
    assert again["mtime"] == runs["first"]["mtime"]
    assert again["summary"]["timing"]["engine_init_s"] == 0.0  # no engine was even built
    assert HIT not in again["log"] and COMPILED not in again["log"]


def test_editing_one_keypoint_file_refits_exactly_that_frame(runs: dict[str, Any]) -> None:
    edited, before = runs["edited"], runs["again"]
    assert edited["code"] == 0, edited["log"][-3000:]
    s = edited["summary"]
    assert [(f["frame"], f["person"]) for f in s["fitted"]] == [("demo_00000", 0)]
    assert s["persons"]["refit_changed"] == {"inputs": 1, "settings": 0, "unrecorded": 0}
    assert s["refit"] == [{"frame": "demo_00000", "person": 0, "reasons": ["inputs"]}]
    assert s["persons"]["skipped_existing"] == 2
    assert edited["mtime"][PERSONS[0]] != before["mtime"][PERSONS[0]]
    for p in PERSONS[1:]:
        assert edited["mtime"][p] == before["mtime"][p]
    res = _load(_write.person_paths(runs["out"], "demo_00000", 0)["pkl"])
    pose = json.loads((runs["data"] / "keypoints" / "demo_00000_keypoints.json").read_text())
    assert res["keypoints_2d"][0, 0] == pytest.approx(pose["people"][0]["pose_keypoints_2d"][0])


def test_second_run_reuses_the_persistent_compile_cache(runs: dict[str, Any]) -> None:
    first, edited, resumed = runs["first"], runs["edited"], runs["resumed"]
    assert HIT not in first["log"]  # fresh cache: compiled, and the program kept
    assert any(n.startswith(f"jit_{PROGRAM}-") for n in runs["entries_first"])
    # one serialised fit program, found and reused by the later processes (no new file)
    assert len([n for n in runs["entries_first"] if n.startswith("export/fit-")]) == 1
    assert HIT in edited["log"]  # the next process loads it
    assert runs["entries_edited"] == runs["entries_first"]  # nothing new was written
    # measured on 2 shared cores: compilation 48.6 s, cache loads 0.75-1.7 s (load average 7);
    # 163 s and 2.8-7.9 s (load average 20); with the multi-hypothesis program, beside one other
    # test process: compilation 39.4 s, cache loads 3.4-8.7 s
    assert _compile_s(edited["log"]) < _compile_s(first["log"]) / 3
    # a new focal length is traced data, not a new program
    assert HIT in resumed["log"] and runs["entries_resumed"] == runs["entries_first"]
    assert _compile_s(resumed["log"]) < _compile_s(first["log"]) / 3


def test_a_warm_run_loads_only_its_three_programs(runs: dict[str, Any]) -> None:
    # every program a process uses costs a load from the cache (~50 ms each on a CPU, 41 of
    # them before the host-side set-up was moved to numpy): a warm run loads the fit program,
    # the VPoser encoder of the starting poses and the projection of the results, and
    # compiles nothing new
    log = runs["edited"]["log"]
    loaded = re.findall(r"Persistent compilation cache hit for 'jit_(\w+)'", log)
    assert log.count("Compiling ") == len(loaded), "a program was compiled, not loaded"
    assert sorted(loaded) == [PROGRAM, "encode", "project"], loaded


def test_ctrl_c_during_a_compiled_call_keeps_completed_persons(runs: dict[str, Any]) -> None:
    stop, before, out = runs["interrupted"], runs["edited"], runs["out"]
    assert stop["code"] == 130, stop["log"][-3000:]
    s = stop["summary"]
    assert s["status"] == "interrupted" and s["exit_code"] == 130
    assert s["interrupted_in"] == "fit"  # the signal landed in the second batch's fit
    assert s["persons"]["fitted"] == 2
    assert s["persons"]["refit_changed"] == {"inputs": 0, "settings": 3, "unrecorded": 0}
    assert stop["tmp"] == []
    for p in PERSONS[:2]:  # the first batch: complete, with the new focal length
        assert _write.outputs_exist(out, *p)
        assert stop["results"][p]["focal_length"] == 4000.0
    last = PERSONS[2]  # interrupted: its earlier result and marker are untouched
    assert stop["marker"][last] == before["marker"][last]
    assert stop["mtime"][last] == before["mtime"][last]
    assert stop["results"][last]["focal_length"] == 5000.0


def test_changing_the_focal_length_refits_every_person(runs: dict[str, Any]) -> None:
    done = runs["resumed"]
    assert done["code"] == 0, done["log"][-3000:]
    s = done["summary"]
    assert [(f["frame"], f["person"]) for f in s["fitted"]] == [PERSONS[2]]
    assert s["persons"]["refit_changed"] == {"inputs": 0, "settings": 1, "unrecorded": 0}
    assert s["persons"]["skipped_existing"] == 2
    focal = {p: r["focal_length"] for p, r in done["results"].items()}
    assert focal == dict.fromkeys(PERSONS, 4000.0)  # with the interrupted run: all 3
    settings = {m["fingerprint"]["settings"] for m in done["marker"].values()}
    assert len(settings) == 1 and settings.isdisjoint(
        m["fingerprint"]["settings"] for m in runs["first"]["marker"].values()
    )
