"""The command line and the pipeline end to end, with a fake fitting engine.

The fake engine (``make_fake_engine``, passed to :func:`jsmplx._cli.main` as a Python object,
the way a user plugs in an engine of their own) places an icosphere in front of the camera at
each person's keypoint centroid, so robustness, resume and atomicity are tested without the real
fitter. Its behaviour is steered by environment variables: ``FAKE_BAD_GENDER`` (the factory
fails for that gender, like a corrupt model file), ``FAKE_INTERRUPT_AFTER`` (Ctrl-C after N
fitted persons), ``FAKE_FAIL_FRAME`` (fit_batch raises for a batch holding that frame).
"""

from __future__ import annotations

import contextlib
import json
import os
import pathlib
import pickle
import signal
import subprocess
import sys
from collections.abc import Iterator

import numpy as np
import pytest
import trimesh
from PIL import Image

from jsmplx import _write
from jsmplx._cli import main
from jsmplx._config import FitConfig
from jsmplx._data import Batch
from jsmplx._pipeline import EngineOptions, FitEngine, PersonResult, RunOptions, run_fit

HERE = pathlib.Path(__file__).resolve().parent
ROOT = HERE.parent
FIT_LOG: list[tuple[str, int]] = []
REFERENCE_KEYS = (
    "camera_rotation",
    "camera_translation",
    "betas",
    "global_orient",
    "left_hand_pose",
    "right_hand_pose",
    "jaw_pose",
    "leye_pose",
    "reye_pose",
    "expression",
    "body_pose",
)
ADDED_KEYS = (
    "body_pose_aa",
    "full_pose",
    "joints_3d",
    "vertices",
    "focal_length",
    "loss",
    "gender",
)


# --------------------------------------------------------------------------- fake engine


class FakeEngine:
    """Returns an icosphere 3 m in front of the camera under each person's keypoints."""

    def __init__(self, options: EngineOptions) -> None:
        self.options = options
        s = trimesh.creation.icosphere(subdivisions=2, radius=0.25)
        self.vertices = np.asarray(s.vertices)
        self.faces = np.asarray(s.faces)
        self.interrupt_after = int(os.environ.get("FAKE_INTERRUPT_AFTER", "-1"))
        self.fail_frame = os.environ.get("FAKE_FAIL_FRAME")

    def fit_batch(self, batch: Batch) -> list[PersonResult]:
        o = self.options
        assert batch.keypoints.shape == (o.batch_size, o.num_targets, 3)
        assert batch.gender == o.gender
        if self.fail_frame and any(r.frame == self.fail_frame for r in batch.rows):
            raise RuntimeError("fake engine bug\n  traceback-like second line")
        out = []
        f = o.config.focal_length
        for i, row in enumerate(batch.rows):
            if 0 <= self.interrupt_after <= len(FIT_LOG):
                raise KeyboardInterrupt
            kp = batch.keypoints[i]
            w, h = batch.image_size[i]
            c = kp[kp[:, 2] > 0, :2].mean(0)
            z = 3.0
            t = np.array([(c[0] - w / 2) * z / f, (c[1] - h / 2) * z / f, z])
            joints = np.zeros((144 if len(kp) == 135 else 127, 3))
            joints[: len(kp), :2] = (kp[:, :2] - [w / 2, h / 2]) * z / f - t[:2]
            out.append(
                PersonResult(
                    camera_rotation=np.eye(3),
                    camera_translation=t,
                    betas=np.zeros(10),
                    global_orient=np.zeros(3),
                    body_pose=np.zeros(32),
                    left_hand_pose=np.zeros(o.config.num_pca_comps),
                    right_hand_pose=np.zeros(o.config.num_pca_comps),
                    jaw_pose=np.zeros(3),
                    leye_pose=np.zeros(3),
                    reye_pose=np.zeros(3),
                    expression=np.zeros(10),
                    body_pose_aa=np.zeros(63),
                    full_pose=np.zeros(165),
                    joints_3d=joints,
                    vertices=self.vertices,
                    faces=self.faces,
                    focal_length=f,
                    loss=[10.0, 5.0, 1.0],
                    gender=o.gender,
                    joints_2d=kp[:, :2] + 2.0,
                    extras={"fake": True},
                )
            )
            FIT_LOG.append((row.frame, row.person))
        return out


def make_fake_engine(options: EngineOptions) -> FitEngine:
    """Factory of :class:`FakeEngine`; fails like a corrupt model for ``FAKE_BAD_GENDER``."""
    if options.gender == os.environ.get("FAKE_BAD_GENDER"):
        raise ValueError(f"models/SMPLX_{options.gender.upper()}.npz: shapedirs is truncated")
    return FakeEngine(options)


def write_fake_frames(
    data_folder: pathlib.Path, n_frames: int, *, seed: int, focal_length: float
) -> None:
    """A fake :class:`~jsmplx._pipeline.DemoDataWriter`: random frames, a sphere as truth."""
    rng = np.random.default_rng(seed)
    s = trimesh.creation.icosphere(subdivisions=2, radius=0.25)
    for i in range(n_frames):
        stem = f"demo{i:03d}"
        _png(data_folder / "images" / f"{stem}.png", 96, 72, seed + i)
        _kp(
            data_folder / "keypoints" / f"{stem}_keypoints.json", {"people": [_person(rng, 96, 72)]}
        )
        gt = data_folder / "ground_truth" / stem
        gt.mkdir(parents=True, exist_ok=True)
        np.savez(gt / "000.npz", joints_3d=rng.normal(size=(127, 3)), vertices=s.vertices)


@contextlib.contextmanager
def terminal_sigint() -> Iterator[None]:
    """Python's own SIGINT handler while the block runs, as in a terminal: a real SIGINT sent to
    this process then raises ``KeyboardInterrupt``, and children started in the block get the
    default SIGINT (``exec`` resets a handled signal). A test session started in the background
    (``make test &``) inherits an ignored SIGINT, which would otherwise pass to both."""
    old = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old)


@pytest.fixture(autouse=True)
def _fresh(monkeypatch: pytest.MonkeyPatch) -> None:
    FIT_LOG.clear()
    for k in ("FAKE_BAD_GENDER", "FAKE_INTERRUPT_AFTER", "FAKE_FAIL_FRAME"):
        monkeypatch.delenv(k, raising=False)
    sys.modules.setdefault("test_cli", sys.modules[__name__])


# --------------------------------------------------------------------------- data helpers


def _flat(rng: np.random.Generator, n: int, w: int, h: int, conf: float = 0.9) -> list[float]:
    xy = rng.uniform([0.3 * w, 0.2 * h], [0.7 * w, 0.8 * h], size=(n, 2))
    return np.concatenate([xy, np.full((n, 1), conf)], 1).ravel().tolist()


def _person(
    rng: np.random.Generator, w: int, h: int, hands: bool = True, **over: object
) -> dict[str, object]:
    p: dict[str, object] = {
        "pose_keypoints_2d": _flat(rng, 25, w, h),
        "face_keypoints_2d": _flat(rng, 70, w, h, 0.5),
    }
    if hands:
        p["hand_left_keypoints_2d"] = _flat(rng, 21, w, h)
        p["hand_right_keypoints_2d"] = _flat(rng, 21, w, h)
    p.update(over)
    return p


def _png(path: pathlib.Path, w: int, h: int, seed: int = 0, fmt: str = "PNG") -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    arr = np.random.default_rng(seed).integers(0, 255, (h, w, 3), dtype=np.uint8)
    Image.fromarray(arr).save(path, format=fmt)


def _kp(path: pathlib.Path, obj: object) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(obj if isinstance(obj, str) else json.dumps(obj))


def _good_folder(d: pathlib.Path, n: int = 3) -> dict[str, tuple[int, int]]:
    """``n`` good frames (the second with two people, one without hands, a .jpg)."""
    rng = np.random.default_rng(1)
    sizes = {}
    for i in range(n):
        w, h = 80 + 8 * i, 60 + 4 * i
        stem = f"good{i}"
        people = [_person(rng, w, h)]
        if i == 1:
            people.append(_person(rng, w, h, hands=False))
        _png(
            d / "images" / (f"{stem}.jpg" if i == 2 else f"{stem}.png"),
            w,
            h,
            i,
            "JPEG" if i == 2 else "PNG",
        )
        _kp(d / "keypoints" / f"{stem}_keypoints.json", {"version": 1.3, "people": people})
        sizes[stem] = (w, h)
    return sizes


def _fit(data: pathlib.Path, out: pathlib.Path, *extra: str) -> int:
    return run_main(
        [
            "fit",
            "--data-folder",
            str(data),
            "--output-folder",
            str(out),
            "--focal-length",
            "200",
            "--batch-size",
            "2",
            "--no-progress",
            *extra,
        ]
    )


def _persons_done(out: pathlib.Path) -> set[tuple[str, int]]:
    return {(p.parent.name, int(p.stem.split(".")[0])) for p in (out / "results").glob("*/*.done")}


def _is_plain(obj: object) -> bool:
    if isinstance(obj, dict):
        return all(isinstance(k, str) and _is_plain(v) for k, v in obj.items())
    if isinstance(obj, list):
        return all(_is_plain(v) for v in obj)
    if isinstance(obj, np.ndarray):
        return obj.dtype != object
    return isinstance(obj, (str, int, float, bool, type(None)))


def run_main(argv: list[str]) -> int:
    """``jsmplx`` in this process with the fake engine (and fake demo frames) passed as objects."""
    return main(argv, engine_factory=make_fake_engine, demo_writer=write_fake_frames)


# --------------------------------------------------------------------------- tests


def test_console_entry_exits_with_the_code_of_main(tmp_path: pathlib.Path) -> None:
    # run() (the console script) leaves fit without the interpreter's teardown: its exit code
    # and its last words must still be those of main()
    argv = ["fit", "--data-folder", str(tmp_path / "missing"), "--output-folder"]
    code = main([*argv, str(tmp_path / "in_process")], engine_factory=make_fake_engine)
    argv.append(str(tmp_path / "out"))
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(HERE), str(ROOT)])}
    cmd = [sys.executable, "-c", "from jsmplx._cli import run; from test_cli import "
           "make_fake_engine; run(engine_factory=make_fake_engine)", *argv]  # fmt: skip
    proc = subprocess.run(cmd, env=env, cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert code != 0 and proc.returncode == code
    assert str(tmp_path / "missing") in proc.stderr
    assert proc.stderr.strip().splitlines()[-1].startswith("jsmplx: complete: 0 persons")
    assert json.loads((tmp_path / "out" / "summary.json").read_text())["failures"]


def test_end_to_end_subprocess(tmp_path: pathlib.Path) -> None:
    data, out = tmp_path / "data", tmp_path / "out"
    sizes = _good_folder(data)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(HERE), str(ROOT)])}
    cmd = [
        sys.executable,
        "-c",
        # the console script's path: run() exits without the interpreter's teardown
        "from jsmplx._cli import run; from test_cli import make_fake_engine; "
        "run(engine_factory=make_fake_engine)",
        "fit",
        "--data_folder",
        str(data),
        "--output_folder",
        str(out),
        "--focal_length",
        "200",
        "--batch_size",
        "2",
        "--mesh-convention",
        "camera",
    ]
    proc = subprocess.run(cmd, env=env, cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "frames/s" in proc.stderr
    expected = {("good0", 0), ("good1", 0), ("good1", 1), ("good2", 0)}
    assert _persons_done(out) == expected
    for stem, person in expected:
        paths = _write.person_paths(out, stem, person)
        with open(paths["pkl"], "rb") as fh:
            res = pickle.load(fh)
        assert _is_plain(res)
        for k in REFERENCE_KEYS + ADDED_KEYS:
            assert k in res, k
        assert res["body_pose"].shape == (1, 32) and res["body_pose_aa"].shape == (1, 63)
        assert res["full_pose"].shape == (1, 165) and res["camera_rotation"].shape == (1, 3, 3)
        assert res["loss"] == [10.0, 5.0, 1.0] and res["focal_length"] == 200.0
        with np.load(paths["npz"], allow_pickle=False) as z:
            assert set(res) == set(z.files)
        mesh = trimesh.load(paths["obj"], process=False, force="mesh")
        assert mesh.vertices.shape == (162, 3)
        cam = res["vertices"] + res["camera_translation"][0]  # camera convention: R = I
        np.testing.assert_allclose(mesh.vertices, cam, atol=1e-5)
        assert trimesh.load(paths["ply"], process=False).vertices.shape == (162, 3)
        assert Image.open(paths["overlay"]).size == sizes[stem]
        assert Image.open(paths["side"]).size == sizes[stem]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "complete" and summary["failures"] == []
    assert summary["frames"]["fitted"] == 3 and summary["persons"]["fitted"] == 4
    assert summary["timing"]["frames_per_s"] > 0
    assert list(_write.tmp_files(out)) == []


def _bad_corpus(d: pathlib.Path) -> dict[str, str]:
    """One file per failure kind, beside good frames; returns {file: expected text}."""
    rng = np.random.default_rng(7)
    k, im = d / "keypoints", d / "images"
    good = json.dumps({"people": [_person(rng, 64, 48)]})
    bad: dict[str, str] = {}

    def frame(stem: str, content: object, image: bool = True) -> pathlib.Path:
        _kp(k / f"{stem}_keypoints.json", content)
        if image:
            _png(im / f"{stem}.png", 64, 48)
        return k / f"{stem}_keypoints.json"

    bad[str(frame("malformed", '{"people": [{"pose_keypoints_2d": [1, 2,, 3]}]}'))] = (
        "malformed JSON"
    )
    bad[str(frame("truncated", good[: len(good) // 3]))] = "truncated JSON"
    p = _person(rng, 64, 48)
    p["hand_left_keypoints_2d"] = p["hand_left_keypoints_2d"][:60]  # type: ignore[index]
    bad[str(frame("wronglen", {"people": [p]}))] = (
        "people[0].hand_left_keypoints_2d has 60 values, expected 63"
    )
    # Detector output as it occurs is repaired, not rejected (test_bad_input_corpus checks the
    # warnings and counts): a NaN coordinate, tiny negative face confidences as OpenPose writes.
    frame("nan", good.replace("0.9", "NaN", 1))
    neg = _person(rng, 64, 48)
    neg["face_keypoints_2d"][2::3] = [-1.7e-4] * 3 + [0.5] * 67  # type: ignore[index]
    frame("negconf", {"version": 1.2, "people": [neg]})
    bad[str(frame("nobody", {"version": 1.3, "people": []}))] = "no people"
    zero = _person(rng, 64, 48, hands=False, face_keypoints_2d=[])
    zero["pose_keypoints_2d"] = [0.0] * 75
    bad[str(frame("zeroconf", {"people": [zero]}))] = "confidences zero"
    frame("garbageimg", good, image=False)
    (im / "garbageimg.png").write_bytes(b"\x89PNG\r\n\x1a\n this is not a png")
    bad[str(im / "garbageimg.png")] = "not a readable image"
    bad[str(frame("noimage", good, image=False))] = "no image"
    _kp(k / "male_keypoints.json", {"people": [_person(rng, 64, 48, gender_gt="male")]})
    _png(im / "male.png", 64, 48)
    bad["models/SMPLX_MALE.npz"] = "shapedirs is truncated"
    return bad


def test_bad_input_corpus(
    tmp_path: pathlib.Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    data, out = tmp_path / "data", tmp_path / "out"
    _good_folder(data)
    bad = _bad_corpus(data)
    monkeypatch.setenv("FAKE_BAD_GENDER", "male")
    code = _fit(data, out, "--gender-label", "gt")
    err = capsys.readouterr().err
    assert code == 0
    summary = json.loads((out / "summary.json").read_text())
    messages = [f["message"] for f in summary["failures"]]
    lines = err.splitlines()
    for file, text in bad.items():
        assert any(file in m and text in m for m in messages), (file, messages)
        assert any(file in line and text in line for line in lines), (file, err)
    assert summary["frames"]["fitted"] == 5
    assert _persons_done(out) == {
        ("good0", 0), ("good1", 0), ("good1", 1), ("good2", 0), ("nan", 0), ("negconf", 0)
    }  # fmt: skip
    assert summary["keypoint_repairs"] == {"nonfinite": 1, "negative_confidence": 3}
    warned = [w for w in summary["warnings"] if "negconf_keypoints.json" in w or "nan_" in w]
    assert len(warned) == 2 and all("\n" not in w for w in warned)
    assert any("people[0].face_keypoints_2d: 3 negative confidences set to 0" in w for w in warned)
    assert ("male", 0) not in _persons_done(out)
    assert list(_write.tmp_files(out)) == []
    # The keypoints-without-image frame is fitted when --image-size is given (grey overlay).
    code = _fit(data, out, "--image-size", "64", "48")
    assert code == 0 and ("noimage", 0) in _persons_done(out)
    assert Image.open(_write.person_paths(out, "noimage", 0)["overlay"]).size == (64, 48)


def test_engine_error_fails_only_its_batch(
    tmp_path: pathlib.Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    data, out = tmp_path / "data", tmp_path / "out"
    _good_folder(data, 3)
    monkeypatch.setenv("FAKE_FAIL_FRAME", "good2")
    assert (
        run_main(
            [
                "fit",
                "--data-folder",
                str(data),
                "--output-folder",
                str(out),
                "--batch-size",
                "1",
                "--no-progress",
                "-q",
            ]
        )
        == 0
    )
    summary = json.loads((out / "summary.json").read_text())
    (fail,) = summary["failures"]
    assert fail["kind"] == "engine" and "fake engine bug" in fail["reason"]
    assert "second line" not in fail["message"] and "\n" not in fail["message"]
    assert fail["frame"] == "good2"
    assert _persons_done(out) == {("good0", 0), ("good1", 0), ("good1", 1)}


def test_nothing_fitted_exits_nonzero(
    tmp_path: pathlib.Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "data" / "images").mkdir(parents=True)
    out = tmp_path / "out"
    assert _fit(tmp_path / "data", out) == 1
    assert "keypoints folder does not exist" in capsys.readouterr().err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["failures"][0]["kind"] == "missing_folder"
    assert summary["exit_code"] == 1
    # An engine factory that cannot build any engine: every frame fails, named, exit code 1.
    _good_folder(tmp_path / "d2", 1)

    def broken(options: EngineOptions) -> FitEngine:
        raise RuntimeError("engine weights/broken.bin: cannot be read")

    argv = ["fit", "--data-folder", str(tmp_path / "d2"), "--output-folder", str(out),
            "--no-progress"]  # fmt: skip
    assert main(argv, engine_factory=broken) == 1
    assert "engine weights/broken.bin: cannot be read" in capsys.readouterr().err
    # The engine is a Python object now: a module:callable string is no option any more.
    with pytest.raises(SystemExit):
        main([*argv, "--engine", "test_cli:make_fake_engine"])


def test_resume_skips_finished_persons(tmp_path: pathlib.Path) -> None:
    data, out = tmp_path / "data", tmp_path / "out"
    _good_folder(data)
    assert _fit(data, out, "-q") == 0
    assert len(FIT_LOG) == 4
    pkl = _write.person_paths(out, "good0", 0)["pkl"]
    before = pkl.stat().st_mtime_ns
    FIT_LOG.clear()
    assert _fit(data, out, "-q") == 0
    assert FIT_LOG == []
    summary = json.loads((out / "summary.json").read_text())
    assert summary["persons"]["skipped_existing"] == 4 and summary["frames"]["fitted"] == 0
    assert pkl.stat().st_mtime_ns == before
    # A person with a missing file is redone; --overwrite redoes all.
    _write.person_paths(out, "good1", 1)["overlay"].unlink()
    assert _fit(data, out, "-q") == 0 and FIT_LOG == [("good1", 1)]
    FIT_LOG.clear()
    assert _fit(data, out, "-q", "--overwrite") == 0 and len(FIT_LOG) == 4


def _run_fit(data: pathlib.Path, out: pathlib.Path, **over: object) -> dict[str, object]:
    """One run through the Python entry with the fake engine; returns summary.json. ``over``
    sets :class:`RunOptions` fields, and :class:`FitConfig` fields prefixed ``cfg_``."""
    cfg = FitConfig(focal_length=200.0, batch_size=2)
    opts = RunOptions(data_folder=data, output_folder=out, progress=False, render=False)
    for k, v in over.items():
        if k.startswith("cfg_"):
            setattr(cfg, k[4:], v)
        else:
            setattr(opts, k, v)
    FIT_LOG.clear()
    run_fit(opts, cfg, make_fake_engine, quiet=True)
    return json.loads((out / "summary.json").read_text())


def _refit(summary: dict[str, object]) -> tuple[set[tuple[str, int]], dict[str, int]]:
    """(persons fitted by the run, ``persons.refit_changed``)."""
    persons = summary["persons"]
    assert isinstance(persons, dict)
    return set(FIT_LOG), persons["refit_changed"]


def test_resume_refits_exactly_the_persons_whose_inputs_or_settings_changed(
    tmp_path: pathlib.Path,
) -> None:
    data, out = tmp_path / "data", tmp_path / "out"
    _good_folder(data)
    everyone = {("good0", 0), ("good1", 0), ("good1", 1), ("good2", 0)}
    model, ckpt = tmp_path / "models", tmp_path / "vposer.npz"
    model.mkdir()
    (model / "SMPLX_NEUTRAL.npz").write_bytes(b"model v1")  # the fake engine reads neither
    ckpt.write_bytes(b"prior v1")
    files = {"model_folder": model, "vposer_ckpt": ckpt}
    none = {"inputs": 0, "settings": 0, "unrecorded": 0}
    assert _refit(_run_fit(data, out, **files)) == (everyone, none)
    assert _refit(_run_fit(data, out, **files)) == (set(), none)
    # another batch size only groups persons differently: nothing is stale
    assert _refit(_run_fit(data, out, **files, cfg_batch_size=3)) == (set(), none)
    # the inputs: one keypoint file (both its persons), one image's size
    kp = data / "keypoints" / "good1_keypoints.json"
    kp.write_text(kp.read_text().replace("0.9", "0.8", 1))
    changed = {**none, "inputs": 2}
    assert _refit(_run_fit(data, out, **files)) == ({("good1", 0), ("good1", 1)}, changed)
    _png(data / "images" / "good0.png", 90, 60)
    assert _refit(_run_fit(data, out, **files)) == ({("good0", 0)}, {**none, "inputs": 1})
    # the settings: the model file, the prior checkpoint, the config, the mesh convention
    all_settings = (everyone, {**none, "settings": 4})
    (model / "SMPLX_NEUTRAL.npz").write_bytes(b"model v2")
    assert _refit(_run_fit(data, out, **files)) == all_settings
    ckpt.write_bytes(b"prior v2")
    assert _refit(_run_fit(data, out, **files)) == all_settings
    assert _refit(_run_fit(data, out, **files, cfg_num_pca_comps=6)) == all_settings
    assert _refit(_run_fit(data, out, **files, mesh_convention="opengl")) == all_settings
    assert _refit(_run_fit(data, out, **files, mesh_convention="opengl")) == (set(), none)
    # a marker written before fingerprints existed; --overwrite refits all, counting nothing
    marker = _write.person_paths(out, "good2", 0)["done"]
    old = json.loads(marker.read_text())
    marker.write_text(json.dumps({"files": old["files"], "time": old["time"]}))
    s = _run_fit(data, out, **files, mesh_convention="opengl")
    assert _refit(s) == ({("good2", 0)}, {**none, "unrecorded": 1})
    assert s["refit"] == [{"frame": "good2", "person": 0, "reasons": ["unrecorded"]}]
    s = _run_fit(data, out, **files, mesh_convention="opengl", overwrite=True)
    assert _refit(s) == (everyone, none)


def test_interrupt_keeps_completed_and_resumes(
    tmp_path: pathlib.Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    data, out = tmp_path / "data", tmp_path / "out"
    _good_folder(data, 3)
    monkeypatch.setenv("FAKE_INTERRUPT_AFTER", "2")
    code = run_main(
        [
            "fit",
            "--data-folder",
            str(data),
            "--output-folder",
            str(out),
            "--focal-length",  # the resuming run below has the same settings
            "200",
            "--batch-size",
            "1",
            "--no-progress",
            "-q",
        ]
    )
    assert code == 130
    done = _persons_done(out)
    assert done == {("good0", 0), ("good1", 0)}
    for stem, person in done:
        assert _write.outputs_exist(out, stem, person)
    assert list(_write.tmp_files(out)) == []
    assert not (out / "results" / "good1" / "001.pkl").exists()  # never started: no partials
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "interrupted" and summary["persons"]["fitted"] == 2
    monkeypatch.delenv("FAKE_INTERRUPT_AFTER")
    FIT_LOG.clear()
    assert _fit(data, out, "-q") == 0
    assert sorted(FIT_LOG) == [("good1", 1), ("good2", 0)]


def test_interrupt_during_write_leaves_no_partial_files(
    tmp_path: pathlib.Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    data, out = tmp_path / "data", tmp_path / "out"
    _good_folder(data, 2)
    real_replace = os.replace
    calls = {"n": 0}

    def replace(src: str, dst: str) -> None:
        calls["n"] += 1
        if calls["n"] == 9:  # person 0 has 7 files + marker; stop in the middle of person 1
            raise KeyboardInterrupt
        real_replace(src, dst)

    monkeypatch.setattr(_write.os, "replace", replace)
    assert _fit(data, out, "-q") == 130
    monkeypatch.setattr(_write.os, "replace", real_replace)
    assert list(_write.tmp_files(out)) == []
    assert _persons_done(out) == {("good0", 0)}
    FIT_LOG.clear()
    assert _fit(data, out, "-q") == 0
    assert sorted(FIT_LOG) == [("good1", 0), ("good1", 1)]


def test_ctrl_c_while_writing_finishes_the_person(
    tmp_path: pathlib.Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    data, out = tmp_path / "data", tmp_path / "out"
    _good_folder(data, 2)
    real_png = _write.write_png
    sent = {"n": 0}

    def png_then_sigint(path: object, image: np.ndarray) -> None:
        real_png(path, image)  # type: ignore[arg-type]
        if sent["n"] == 0:  # a real SIGINT while the first person's files are being written
            sent["n"] = 1
            os.kill(os.getpid(), signal.SIGINT)

    monkeypatch.setattr(_write, "write_png", png_then_sigint)
    with terminal_sigint():
        assert _fit(data, out, "-q") == 130
    assert _persons_done(out) == {("good0", 0)}  # finished despite the signal, nothing more
    assert _write.outputs_exist(out, "good0", 0)
    assert list(_write.tmp_files(out)) == []
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "interrupted" and summary["persons"]["fitted"] == 1


def test_writing_overlaps_the_next_fit(
    tmp_path: pathlib.Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # The command line writes a fitted batch on its writer thread while it fits the next one:
    # with slow writing (a sleep per picture), the second batch's fit must start before the
    # first batch's last picture is written, on another thread, and every person is written.
    import threading
    import time

    data, out = tmp_path / "data", tmp_path / "out"
    _good_folder(data, 3)  # 4 persons: batches of 2
    real_png, real_fit = _write.write_png, FakeEngine.fit_batch
    events: list[tuple[str, float, str]] = []

    def slow_png(path: object, image: np.ndarray) -> None:
        time.sleep(0.05)
        real_png(path, image)  # type: ignore[arg-type]
        events.append(("png", time.perf_counter(), threading.current_thread().name))

    def timed_fit(self: FakeEngine, batch: Batch) -> list[PersonResult]:
        events.append(("fit", time.perf_counter(), threading.current_thread().name))
        return real_fit(self, batch)

    monkeypatch.setattr(_write, "write_png", slow_png)
    monkeypatch.setattr(FakeEngine, "fit_batch", timed_fit)
    assert _fit(data, out, "-q") == 0
    assert len(_persons_done(out)) == 4
    fits = [t for kind, t, _ in events if kind == "fit"]
    pngs = [t for kind, t, _ in events if kind == "png"]
    assert len(fits) == 2 and len(pngs) >= 8  # overlay and side view per person, scenes
    first_batch_pngs = sorted(pngs)[:4]  # the two persons of batch 1: 2 pictures each
    assert fits[1] < first_batch_pngs[-1]  # batch 2 was fitted while batch 1 was written
    assert {name for kind, _, name in events if kind == "png"} == {"jsmplx-write"}
    assert {name for kind, _, name in events if kind == "fit"} == {"MainThread"}


def test_reference_config_and_underscore_flags(
    tmp_path: pathlib.Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from test_io import REFERENCE_YAML

    data, out = tmp_path / "data", tmp_path / "out"
    _good_folder(data, 1)
    cfg = tmp_path / "fit_smplx.yaml"
    cfg.write_text(REFERENCE_YAML + "some_new_key: 3\n")
    code = run_main(
        [
            "fit",
            "--config",
            str(cfg),
            "--data_folder",
            str(data),
            "--output_folder",
            str(out),
            "--use_face_contour",
            "True",
            "--no-collision",
            "--max_persons",
            "1",
            "--no-progress",
            "--mesh-convention",
            "reference",
        ]
    )
    assert code == 0
    err = capsys.readouterr().err
    assert "unknown keys ignored: some_new_key" in err
    assert "model_folder 'models' does not exist" in err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["config"]["use_face_contour"] is True
    assert summary["config"]["interpenetration"] is False
    assert summary["config"]["focal_length"] == 5000.0
    with np.load(_write.person_paths(out, "good0", 0)["npz"]) as z:
        assert z["keypoints_2d"].shape == (135, 3) and str(z["mesh_convention"]) == "reference"
        mesh = trimesh.load(
            _write.person_paths(out, "good0", 0)["obj"], process=False, force="mesh"
        )
        np.testing.assert_allclose(mesh.vertices, z["vertices"] * [1, -1, -1], atol=1e-5)
    bad = tmp_path / "bad.yaml"
    bad.write_text("shape_weights: [1, 2]\n")
    assert main(["fit", "--config", str(bad), "--data-folder", str(data)]) == 2
    assert "shape_weights has 2 stages" in capsys.readouterr().err


def test_render_and_demo_commands(tmp_path: pathlib.Path) -> None:
    data, out = tmp_path / "data", tmp_path / "out"
    sizes = _good_folder(data, 2)
    assert _fit(data, out, "-q", "--mesh-convention", "opengl", "--no-vertices") == 0
    overlay = _write.person_paths(out, "good1", 1)["overlay"]
    first = np.asarray(Image.open(overlay))
    overlay.unlink()
    assert main(["render", "--results", str(out), "--no-progress", "-q"]) == 0
    again = np.asarray(Image.open(overlay))
    assert again.shape[:2][::-1] == sizes["good1"]
    np.testing.assert_array_equal(again, first)  # re-rendered from the opengl mesh file
    demo = tmp_path / "demo"
    code = run_main(
        [
            "demo",
            "--frames",
            "2",
            "--output-folder",
            str(demo),
            "--focal-length",
            "200",
            "--no-progress",
            "-q",
        ]
    )
    assert code == 0
    report = json.loads((demo / "report.json").read_text())
    assert report["persons_fitted"] == 2
    assert set(report["accuracy_mm"]) == {"pa_mpjpe_body_mm", "pa_mpjpe_mm", "v2v_mm"}
    assert report["accuracy_mm"]["v2v_mm"] < 1e-3  # the fake engine returns the true sphere
    assert (demo / "report.txt").read_text().startswith("jsmplx demo report")
    assert (
        main(
            [
                "evaluate",
                "--results",
                str(demo),
                "--ground-truth",
                str(demo / "data" / "ground_truth"),
                "-q",
            ]
        )
        == 0
    )


@pytest.mark.parametrize(
    "command", [[], ["fit"], ["demo"], ["render"], ["evaluate"], ["vposer"], ["vposer", "train"]]
)
def test_help_is_complete(command: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as info:
        main([*command, "--help"])
    assert info.value.code == 0
    text = capsys.readouterr().out
    assert "usage: jsmplx" in text
    if command == ["fit"]:
        for flag in (
            "--data-folder",
            "--data_folder",
            "--output-folder",
            "--output_folder",
            "--model-folder",
            "--model_folder",
            "--gender",
            "--vposer-ckpt",
            "--vposer_ckpt",
            "--config",
            "--batch-size",
            "--focal-length",
            "--max-persons",
            "--use-face-contour",
            "--no-collision",
            "--overwrite",
            "--image-size",
            "--mesh-convention",
            "exit codes",
        ):
            assert flag in text, flag


def test_procrustes_recovers_similarity() -> None:
    from jsmplx._pipeline import procrustes_align

    rng = np.random.default_rng(0)
    gt = rng.normal(size=(30, 3))
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.linalg.det(q))
    pred = 2.5 * gt @ q.T + [1.0, -2.0, 3.0]
    np.testing.assert_allclose(procrustes_align(pred, gt), gt, atol=1e-10)


def test_real_openpose_photos_all_persons_and_scene(
    tmp_path: pathlib.Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # Real OpenPose output (tests/data/real_openpose): every person is fitted, the tiny negative
    # face confidences are repaired with a warning and counted, and each image gets one scene
    # picture holding all its persons (z-buffered), also re-made by `jsmplx render`. The
    # scenes of both commands reuse the persons' overlay rasters: one rasterisation for each
    # overlay and side view, none for the scenes.
    from jsmplx import _render
    from jsmplx._pipeline import scene_path
    from jsmplx._render import load_image

    calls = []
    rasterize = _render.rasterize
    monkeypatch.setattr(_render, "rasterize", lambda *a, **k: calls.append(1) or rasterize(*a, **k))
    data, out = HERE / "data" / "real_openpose", tmp_path / "out"
    assert run_main(["fit", "--data-folder", str(data), "--output-folder", str(out),
                     "--batch-size", "4", "--focal-length", "200", "--no-progress",
                     "-q"]) == 0  # fmt: skip
    assert len(calls) == 2 * 5
    summary = json.loads((out / "summary.json").read_text())
    assert summary["persons"]["fitted"] == 5 and summary["failures"] == []
    assert summary["keypoint_repairs"]["negative_confidence"] == 14
    assert summary["keypoint_formats"] == {"openpose25": 2}
    assert summary["warnings"] == [
        f"{data / 'keypoints' / 'im1857_keypoints.json'}: people[1].face_keypoints_2d: "
        "14 negative confidences set to 0"
    ]
    for stem, n in (("im1097", 1), ("im1857", 4)):
        image = load_image(data / "images" / f"{stem}.jpg")
        scene = np.asarray(Image.open(scene_path(out, stem)))
        assert scene.shape == image.shape
        for p in range(n):
            with np.load(_write.person_paths(out, stem, p)["npz"]) as z:
                t, f, c = z["camera_translation"][0], float(z["focal_length"]), z["camera_center"]
                assert int(z["person_id"]) == -1 and str(z["keypoint_format"]) == "openpose25"
            u, v = (f * t[:2] / t[2] + c).round().astype(int)  # the sphere's centre
            if 0 <= u < image.shape[1] and 0 <= v < image.shape[0]:
                assert np.abs(scene[v, u].astype(int) - image[v, u]).max() > 10, (stem, p)
        overlay = np.asarray(Image.open(_write.person_paths(out, stem, 0)["overlay"]))
        assert scene.shape == overlay.shape
    first = np.asarray(Image.open(scene_path(out, "im1857")))
    scene_path(out, "im1857").unlink()
    calls.clear()
    assert main(["render", "--results", str(out), "--data-folder", str(data), "-q"]) == 0
    np.testing.assert_array_equal(np.asarray(Image.open(scene_path(out, "im1857"))), first)
    assert len(calls) == 2 * 5  # `jsmplx render` reuses the rasters for the scenes too


def test_keypoint_format_flag_and_config_key(
    tmp_path: pathlib.Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # An MMPose whole-body result beside an OpenPose file: both fitted; the flag forces one
    # format, and a config file naming an unknown format is a usage error.
    rng = np.random.default_rng(5)
    data, out = tmp_path / "data", tmp_path / "out"
    _good_folder(data, 1)
    xy = rng.uniform([20.0, 15.0], [60.0, 45.0], size=(133, 2))
    _kp(data / "keypoints" / "mm.json",
        [{"keypoints": xy.tolist(), "keypoint_scores": [0.9] * 133, "bbox": [[0, 0, 80, 60]]}])
    _png(data / "images" / "mm.png", 80, 60)
    assert run_main(["fit", "--data-folder", str(data), "--output-folder", str(out),
                     "--focal-length", "200", "--no-progress", "-q"]) == 0  # fmt: skip
    summary = json.loads((out / "summary.json").read_text())
    assert summary["keypoint_formats"] == {"coco_wholebody133": 1, "openpose25": 1}
    with np.load(_write.person_paths(out, "mm", 0)["npz"]) as z:
        assert str(z["keypoint_format"]) == "coco_wholebody133"
        np.testing.assert_allclose(z["keypoints_2d"][7, :2], xy[9], rtol=1e-6)  # left wrist
    code = run_main(["fit", "--data-folder", str(data), "--output-folder", str(tmp_path / "o2"),
                     "--keypoint-format", "coco17", "--no-progress", "-q"])  # fmt: skip
    summary = json.loads((tmp_path / "o2" / "summary.json").read_text())
    assert code == 1 and summary["persons"]["fitted"] == 0
    assert {f["kind"] for f in summary["failures"]} == {"format", "length"}
    cfg = tmp_path / "c.yaml"
    cfg.write_text("keypoint_format: coco99\n")
    assert main(["fit", "--config", str(cfg), "--data-folder", str(data)]) == 2
    assert "keypoint_format 'coco99' is not one of" in capsys.readouterr().err


def test_scene_reuses_an_overlay_raster_only_for_the_saved_vertices(tmp_path: pathlib.Path) -> None:
    # The fit's scene picture reuses each person's overlay raster when the saved results give
    # the vertices and camera that overlay was drawn with; otherwise it rasterises the saved
    # mesh. A deliberately wrong raster shows which path was taken.
    from jsmplx._pipeline import _ScenePart, _write_scene, scene_path
    from jsmplx._render import crop_raster, rasterize

    s = trimesh.creation.icosphere(subdivisions=2, radius=0.4)
    v = np.asarray(s.vertices) + [0.0, 0.0, 3.0]
    faces = np.asarray(s.faces, np.int64)
    f, c, size = 80.0, np.array([32.0, 24.0]), (64, 48)
    paths = _write.person_paths(tmp_path, "im", 0)
    paths["npz"].parent.mkdir(parents=True)
    np.savez(paths["npz"], vertices=v, camera_rotation=np.eye(3), camera_translation=np.zeros(3),
             image_size=np.array(size), focal_length=np.array(f), camera_center=c)  # fmt: skip
    _write.write_mesh(paths["obj"], v, faces)

    def scene(parts: dict | None) -> np.ndarray:
        _write_scene(tmp_path, "im", None, parts)
        return np.asarray(Image.open(scene_path(tmp_path, "im")))

    from_files = scene(None)
    shifted = crop_raster(rasterize(v + [0.3, 0.0, 0.0], faces, f, c, size))  # the wrong raster
    cam = (f, c, size)
    assert not np.array_equal(scene({0: _ScenePart(faces, v, cam, shifted)}), from_files)
    np.testing.assert_array_equal(scene({0: _ScenePart(faces, v + 1e-9, cam, shifted)}), from_files)
    other = (f * 1.01, c, size)
    np.testing.assert_array_equal(scene({0: _ScenePart(faces, v, other, shifted)}), from_files)
    right = crop_raster(rasterize(v, faces, f, c, size))
    np.testing.assert_array_equal(scene({0: _ScenePart(faces, v, cam, right)}), from_files)
