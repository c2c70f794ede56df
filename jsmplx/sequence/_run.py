"""``jsmplx fit --sequence``: a data folder whose frames are a video, fitted as tracks.

Frames are the keypoint files of ``<data>/keypoints`` in name order (numbered video frames);
image sizes come from ``<data>/images/<stem>.*`` (or ``--image-size``). Persons are tracked
(:func:`jsmplx.sequence.track_persons`), every track is fitted by
:func:`jsmplx.sequence.fit_tracks`, and the outputs are written atomically:

- per frame and track, as ``jsmplx fit`` writes them, with the track id as the person index:
  ``results/<frame>/<track:03d>.pkl`` / ``.npz`` (plus ``meshes/…obj``), with
  ``missing_detection`` set on frames filled by the temporal terms alone;
- per track, an animation file in the AMASS SMPL-X layout: ``animations/track_<id:03d>.npz``
  (:func:`jsmplx.sequence.amass_arrays`, with ``missing`` and ``frame_index`` per frame);
- ``sequence_summary.json``: frames, tracks (frames, missing frames, OpenPose id), problems
  and timing.

A bad keypoint file or person is reported in one line naming the file and left out; the other
frames are still fitted.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
import sys
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = ["SequenceRun", "read_video_keypoints", "run_sequence"]


@dataclass
class SequenceRun:
    """What :func:`run_sequence` did: ``frames`` (names), ``tracks`` (one dict each),
    ``problems`` (one-line messages), ``timing`` (seconds) and ``exit_code``."""

    frames: list[str] = field(default_factory=list)
    tracks: list[dict[str, Any]] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)
    timing: dict[str, float] = field(default_factory=dict)
    exit_code: int = 0
    track_objects: list[Any] = field(default_factory=list, repr=False)
    results: list[dict[str, Any]] = field(default_factory=list, repr=False)


def _person_id(entry: Any) -> int:
    pid = entry.get("person_id", -1) if isinstance(entry, dict) else -1
    if isinstance(pid, list):
        pid = pid[0] if pid else -1
    try:
        return int(pid)
    except (TypeError, ValueError):
        return -1


def read_video_keypoints(
    data_folder: pathlib.Path,
    *,
    keyp_folder: str = "keypoints",
    img_folder: str = "images",
    image_size: tuple[int, int] | None = None,
    use_face_contour: bool = False,
) -> tuple[list[str], list[list[np.ndarray]], list[list[int]], list[np.ndarray | None], list[str]]:
    """Read the frames of a video data folder (module docstring).

    Returns frame names, per frame the SMPLify-X targets and the OpenPose ``person_id`` of
    each usable person, the image size ``(W, H)`` of each frame (None when unknown) and the
    one-line problems found.
    """
    from .._data import _find_images
    from .._data import image_size as read_size
    from .._openpose_io import KeypointError, parse_keypoints, smplifyx_targets

    kdir = pathlib.Path(data_folder) / keyp_folder
    files = sorted(kdir.glob("*_keypoints.json")) if kdir.is_dir() else []
    names, targets, ids, sizes, problems = [], [], [], [], []
    images = _find_images(pathlib.Path(data_folder) / img_folder)
    if not files:
        problems.append(f"{kdir}: no *_keypoints.json files")
    for path in files:
        stem = path.name[: -len("_keypoints.json")]
        names.append(stem)
        tg: list[np.ndarray] = []
        pid: list[int] = []
        try:
            raw = json.loads(path.read_bytes().decode("utf-8"))
            fk = parse_keypoints(raw, str(path))
            problems.extend(str(e) for e in fk.errors)
            for person in fk.people:
                tg.append(smplifyx_targets(person, use_face_contour).astype(np.float64))
                pid.append(_person_id(raw["people"][person.index]))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
            problems.append(f"{path}: cannot read keypoints ({type(err).__name__}: {err})")
        except KeypointError as err:
            problems.append(str(err))
        targets.append(tg)
        ids.append(pid)
        size = None
        img = images.get(stem)
        if img is not None:
            try:
                size = np.asarray(read_size(img), np.float64)
            except (OSError, ValueError) as err:
                problems.append(f"{img}: cannot read the image size ({err})")
        if size is None and image_size is not None:
            size = np.asarray(image_size, np.float64)
        if size is None:
            problems.append(f"{path}: no image of this frame and no --image-size: frame left out")
            targets[-1], ids[-1] = [], []
        sizes.append(size)
    return names, targets, ids, sizes, problems


def run_sequence(
    data_folder: str | pathlib.Path,
    output_folder: str | pathlib.Path,
    config: Any = None,
    *,
    model_folder: pathlib.Path | None = None,
    vposer_ckpt: pathlib.Path | None = None,
    gender: str = "neutral",
    image_size: tuple[int, int] | None = None,
    keyp_folder: str = "keypoints",
    img_folder: str = "images",
    write_meshes: bool = True,
    quiet: bool = False,
) -> SequenceRun:
    """Fit a video data folder as tracks and write all outputs (module docstring). ``config``
    is a :class:`jsmplx.FitConfig` (its stage weights, prior, model options and the
    ``sequence_*`` / ``temporal_*`` settings); never raises for bad input."""
    from .. import make_problem
    from .._config import FitConfig
    from .._engine import SMPLifyXEngine
    from .._pipeline import EngineOptions
    from .._write import write_json, write_person_result
    from ._amass import amass_arrays, write_amass
    from ._driver import fit_tracks
    from ._solve import SequenceOptions
    from ._temporal import default_temporal_weights
    from ._tracking import track_persons

    t_start = time.perf_counter()
    cfg = config if config is not None else FitConfig()
    out = pathlib.Path(output_folder)
    run = SequenceRun()
    log = (lambda m: None) if quiet else (lambda m: sys.stderr.write(m + "\n"))  # noqa: E731
    names, targets, ids, sizes, problems = read_video_keypoints(
        pathlib.Path(data_folder), keyp_folder=keyp_folder, img_folder=img_folder,
        image_size=image_size, use_face_contour=cfg.use_face_contour,
    )  # fmt: skip
    run.frames, run.problems = names, problems
    for p in problems:
        log(f"warning: {p}")
    body = [[t[:25] for t in frame] for frame in targets]
    tracks = track_persons(body, ids, max_gap=cfg.sequence_max_gap)
    run.timing["read_track_s"] = time.perf_counter() - t_start
    if not tracks:
        run.exit_code = 3
        log("sequence: no person to fit")
        _summary(out, run, write_json)
        return run
    t0 = time.perf_counter()
    k_targets = 135 if cfg.use_face_contour else 118
    no_coll = dataclasses.replace(cfg, interpenetration=False)
    engine = SMPLifyXEngine(EngineOptions(no_coll, gender, model_folder, vposer_ckpt, k_targets, 1))
    model = engine.model
    problem = make_problem(model, engine.prior, rho=cfg.rho, depth_weight=cfg.depth_loss_weight,
                           ignore_targets=tuple(cfg.joints_to_ign), use_hands=cfg.use_hands,
                           use_face=cfg.use_face)  # fmt: skip
    run.timing["engine_init_s"] = time.perf_counter() - t0
    track_targets, track_sizes, spans = [], [], []
    for tr in tracks:
        f0, f1 = int(tr.frames[0]), int(tr.frames[-1])
        tt = np.zeros((f1 - f0 + 1, k_targets, 3))
        for f, d in zip(tr.frames, tr.detections, strict=True):
            tt[f - f0] = targets[f][d]
        sz = [sizes[f] if sizes[f] is not None else sizes[int(tr.frames[0])]
              for f in range(f0, f1 + 1)]  # fmt: skip
        track_targets.append(tt)
        track_sizes.append(np.stack(sz))
        spans.append((f0, f1))
    opts = SequenceOptions(window=cfg.sequence_window, stride=cfg.sequence_stride,
                           init_iters=cfg.sequence_init_iters, iters=cfg.sequence_iters,
                           init_hypotheses=cfg.sequence_init_hypotheses,
                           max_gap=cfg.sequence_max_gap,
                           frame_rate=cfg.sequence_frame_rate)  # fmt: skip
    temporal = default_temporal_weights(
        joint_velocity=cfg.temporal_joint_velocity,
        joint_acceleration=cfg.temporal_joint_acceleration,
        pose_velocity=cfg.temporal_pose_velocity,
        transl_acceleration=cfg.temporal_transl_acceleration,
        dtype=model.v_template.dtype,
    )
    t0 = time.perf_counter()
    results = fit_tracks(model, track_targets, track_sizes, prior=engine.prior,
                         focal_length=cfg.focal_length, schedule=engine.schedule,
                         temporal=temporal, options=opts, problem=problem,
                         with_vertices=write_meshes)  # fmt: skip
    run.timing["fit_s"] = time.perf_counter() - t0
    run.track_objects, run.results = list(tracks), results
    t0 = time.perf_counter()
    faces = np.asarray(model.faces)
    for tr, res, (f0, f1), tsz in zip(tracks, results, spans, track_sizes, strict=True):
        det = {int(f): int(d) for f, d in zip(tr.frames, tr.detections, strict=True)}
        for i, f in enumerate(range(f0, f1 + 1)):
            d = _frame_result(res, i, cfg.focal_length, tsz[i], gender, tr.track_id,
                              det.get(f, -1), names[f])  # fmt: skip
            verts = res["vertices"][i] if write_meshes else None
            write_person_result(out, names[f], tr.track_id, d, verts, faces if write_meshes
                                else None, None, write_ply=False)  # fmt: skip
        arrays = amass_arrays(res["full_pose"], res["var_transl"], res["betas"], gender=gender,
                              frame_rate=opts.frame_rate,
                              extra={"missing": res["missing"],
                                     "frame_index": np.arange(f0, f1 + 1),
                                     "track_id": np.asarray(tr.track_id),
                                     "person_id": np.asarray(tr.person_id)})  # fmt: skip
        write_amass(out / "animations" / f"track_{tr.track_id:03d}.npz", arrays)
        run.tracks.append({
            "track": tr.track_id, "person_id": tr.person_id, "first_frame": names[f0],
            "last_frame": names[f1], "frames": f1 - f0 + 1,
            "missing_frames": [names[f0 + int(i)] for i in np.flatnonzero(res["missing"])],
            "betas": [float(b) for b in res["betas"]],
            "animation": f"animations/track_{tr.track_id:03d}.npz",
        })  # fmt: skip
    run.timing["write_s"] = time.perf_counter() - t0
    run.timing["total_s"] = time.perf_counter() - t_start
    n = sum(len(r["missing"]) for r in results if r)
    run.timing["frames_per_s"] = len(names) / max(run.timing["total_s"], 1e-9)
    run.timing["track_frames_per_s"] = n / max(run.timing["total_s"], 1e-9)
    log(f"sequence: {len(names)} frames, {len(tracks)} tracks, "
        f"{run.timing['total_s']:.1f} s ({run.timing['frames_per_s']:.2f} frames/s)")  # fmt: skip
    _summary(out, run, write_json)
    return run


def _frame_result(
    res: dict[str, Any], i: int, focal: float, size: np.ndarray, gender: str, track: int,
    detection: int, frame: str,
) -> dict[str, Any]:  # fmt: skip
    """The ``<track>.pkl`` content of one frame, in the keys and shapes of ``jsmplx fit``."""
    t = np.asarray(res["var_transl"][i], np.float32)
    d: dict[str, Any] = {"camera_rotation": np.eye(3, dtype=np.float32)[None],
                         "camera_translation": t[None]}  # fmt: skip
    keys = {"betas": "var_betas", "global_orient": "var_global_orient",
            "left_hand_pose": "var_left_hand_pose", "right_hand_pose": "var_right_hand_pose",
            "jaw_pose": "var_jaw_pose", "leye_pose": "var_leye_pose",
            "reye_pose": "var_reye_pose", "expression": "var_expression",
            "body_pose": "var_body", "body_pose_aa": "body_pose",
            "full_pose": "full_pose"}  # fmt: skip
    for k, src in keys.items():
        d[k] = np.asarray(res[src][i], np.float32).reshape(1, -1)
    joints = np.asarray(res["joints"][i], np.float32)
    d["joints_3d_camera"] = joints
    d["joints_3d"] = joints - t
    if "vertices" in res:
        d["vertices"] = np.asarray(res["vertices"][i], np.float32) - t
    d["focal_length"] = float(focal)
    d["camera_center"] = (np.asarray(size, np.float32) / 2.0).astype(np.float32)
    d["image_size"] = np.asarray(size, np.int32)
    d["gender"] = gender
    d["image"] = frame
    d["person"] = int(track)
    d["track"] = int(track)
    d["detection"] = int(detection)
    d["missing_detection"] = bool(res["missing"][i])
    d["mesh_convention"] = "camera"
    return d


def _summary(out: pathlib.Path, run: SequenceRun, write_json: Any) -> None:
    write_json(out / "sequence_summary.json", {
        "frames": len(run.frames), "tracks": run.tracks, "problems": run.problems,
        "timing": run.timing, "exit_code": run.exit_code,
    })  # fmt: skip
