"""Fitting tracked persons: per-frame warm start, window solve, blending, final bodies.

:func:`fit_tracks` takes the SMPLify-X targets of each track (one row per frame of the track,
zero confidences where the track has no detection) and runs

1. a per-frame fit of every detected frame (:func:`jsmplx.fit`, a small budget) — the warm
   start; frames without a detection take the values interpolated from their neighbours;
2. the window solve of :func:`jsmplx.sequence.solve_windows` on windows of ``W`` frames,
   ``stride`` apart, of all tracks at once, with one shape per track;
3. the blend of overlapping windows (:func:`jsmplx.sequence.blend_windows`) and one
   :func:`jsmplx.forward` pass per frame for the outputs.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Float

from .._fit import FitOptions, fit
from .._forward import forward
from .._model import SMPLXModel
from .._objective import (
    BodyPrior,
    FitProblem,
    FitVariables,
    FrameData,
    StageWeights,
    body_params,
    default_schedule,
    make_problem,
)
from ._solve import SequenceOptions, SequenceVariables, blend_windows, solve_windows, window_starts
from ._temporal import TemporalWeights, default_temporal_weights

__all__ = ["fit_tracks", "interpolate_missing"]

_FIELDS = ("transl", "global_orient", "body", "betas", "expression", "jaw_pose", "leye_pose",
           "reye_pose", "left_hand_pose", "right_hand_pose")  # fmt: skip


def interpolate_missing(
    values: Float[np.ndarray, "T ..."], seen: np.ndarray, nearest: bool = False
) -> np.ndarray:
    """Fill the rows of ``values`` where ``seen`` is False by linear interpolation in time
    between the nearest seen rows (constant beyond the first / last); ``nearest`` copies the
    nearest seen row instead. Host-side numpy."""
    t = np.arange(values.shape[0])
    ok = np.flatnonzero(seen)
    if ok.size == 0:
        return np.zeros_like(values)
    flat = values.reshape(values.shape[0], -1)
    if nearest:
        pick = ok[np.abs(t[:, None] - ok[None]).argmin(1)]
        return values[pick]
    out = np.stack([np.interp(t, ok, flat[ok, j]) for j in range(flat.shape[1])], 1)
    return out.reshape(values.shape)


def _frame_data(targets: np.ndarray, sizes: np.ndarray, focal: float, dtype: Any) -> FrameData:
    t = np.where(np.isfinite(targets), targets, 0.0)
    t[t[..., 2] < 0] = 0.0
    return FrameData(
        keypoints=jnp.asarray(t[..., :2], dtype),
        confidence=jnp.asarray(t[..., 2], dtype),
        focal_length=jnp.full(t.shape[:-2], focal, dtype),
        center=jnp.asarray(sizes / 2.0, dtype),
        image_height=jnp.asarray(sizes[..., 1], dtype),
        init_depth=jnp.zeros(t.shape[:-2], dtype),
    )


def _outputs(problem: FitProblem, v: FitVariables, with_vertices: bool) -> dict[str, Any]:
    @jax.jit
    def run(v: FitVariables) -> dict[str, Any]:
        def one(x: FitVariables) -> dict[str, Any]:
            params, pose63 = body_params(problem, x)
            out = forward(problem.model, params)
            d = {"body_pose": pose63, "full_pose": out.full_pose, "joints": out.joints}
            if with_vertices:
                d["vertices"] = out.vertices
            return d

        return jax.lax.map(one, v, batch_size=32)

    return jax.tree_util.tree_map(np.asarray, run(v))


def fit_tracks(
    model: SMPLXModel,
    targets: Sequence[Float[np.ndarray, "T K 3"]],
    image_sizes: Sequence[Float[np.ndarray, "T 2"]] | Float[np.ndarray, " 2"],
    *,
    prior: BodyPrior,
    focal_length: float = 5000.0,
    schedule: StageWeights | None = None,
    temporal: TemporalWeights | None = None,
    options: SequenceOptions | None = None,
    problem: FitProblem | None = None,
    with_vertices: bool = True,
) -> list[dict[str, Any]]:
    """Fit every track (module docstring); numpy in, numpy out.

    ``targets[k]`` are the SMPLify-X targets ``(x, y, confidence)`` of track ``k``, one row
    per frame, all-zero rows where the track has no detection; ``image_sizes`` ``(W, H)`` per
    frame of each track, or one for all. Returns per track a dict: ``var_<field>`` (frame
    axis; ``var_betas`` is the track's one shape, repeated), ``betas``, ``body_pose`` (T,
    63), ``full_pose`` (T, 165), ``joints``, ``vertices`` (when ``with_vertices``),
    ``missing`` (T,) (frames filled by the temporal terms alone), ``stage_losses`` of its
    windows and the per-frame warm start (``init_<field>``).
    """
    dtype = np.dtype(model.v_template.dtype)
    options = options or SequenceOptions()
    if problem is None:
        problem = make_problem(model, prior)
    if schedule is None:
        schedule = default_schedule(dtype)
    if temporal is None:
        temporal = default_temporal_weights(dtype=dtype)
    targets = [np.asarray(t, np.float64) for t in targets]
    per_track = isinstance(image_sizes, list | tuple) and all(np.ndim(s) == 2 for s in image_sizes)
    if per_track:
        sizes = [np.asarray(s, np.float64).reshape(-1, 2) for s in image_sizes]
    else:
        one = np.asarray(image_sizes, np.float64).reshape(2)
        sizes = [np.broadcast_to(one, (len(t), 2)) for t in targets]
    seen = [(np.nan_to_num(t[..., 2]) > 0).any(-1) for t in targets]

    # 1. per-frame warm start of all detected frames
    rows = [(k, i) for k, s in enumerate(seen) for i in np.flatnonzero(s)]
    init_iters = options.init_iters
    # options.init_hypotheses starting points per frame, in chunks of 32 rows (frames ×
    # hypotheses): the warm start as measured in benchmarks/RESULTS.md ("Video")
    k = max(1, options.init_hypotheses)
    fopts = FitOptions(max_iters=init_iters, camera_iters=min(30, init_iters),
                       use_collision=False, history=options.history, hypotheses=k,
                       keep=min(2, k), chunk=max(1, 32 // k))  # fmt: skip
    per: dict[str, Any] = {}
    if rows:
        per = fit(model, np.stack([targets[k][i] for k, i in rows]),
                  np.stack([sizes[k][i] for k, i in rows]), prior=prior,
                  focal_lengths=focal_length, schedule=schedule, options=fopts,
                  problem=problem)  # fmt: skip
    init: list[dict[str, np.ndarray]] = []
    pos = 0
    for s in seen:
        n = int(s.sum())
        d = {}
        for f in _FIELDS:
            full = np.zeros((len(s), *per[f"var_{f}"].shape[1:])) if rows else None
            if full is None:
                break
            full[s] = per[f"var_{f}"][pos : pos + n]
            d[f] = interpolate_missing(full, s, nearest=(f == "global_orient"))
        pos += n
        init.append(d)

    # 2. windows of all tracks, solved together
    w, stride = options.window, options.stride
    win_track, win_start, win_data, win_vars = [], [], [], []
    for k, t in enumerate(targets):
        if not seen[k].any():
            continue
        for st in window_starts(len(t), w, stride):
            idx = st + np.arange(w)
            pad = idx >= len(t)
            idx = np.minimum(idx, len(t) - 1)
            tt = t[idx].copy()
            tt[pad] = 0.0
            win_track.append(k)
            win_start.append(st)
            win_data.append((tt, sizes[k][idx]))
            b = init[k]["betas"][seen[k]].mean(0)
            win_vars.append({f: (b if f == "betas" else init[k][f][idx]) for f in _FIELDS})
    results: list[dict[str, Any]] = [dict() for _ in targets]
    if not win_track:
        return results
    data = _frame_data(np.stack([d[0] for d in win_data]), np.stack([d[1] for d in win_data]),
                       focal_length, dtype)  # fmt: skip
    sv0 = SequenceVariables(**{f: jnp.asarray(np.stack([v[f] for v in win_vars]), dtype)
                               for f in _FIELDS})  # fmt: skip
    track = np.asarray(win_track)
    sv, losses = solve_windows(problem, schedule, temporal, data, sv0, jnp.asarray(track),
                               len(targets), options)  # fmt: skip
    sv = jax.tree_util.tree_map(np.asarray, sv)
    losses = np.asarray(losses)

    # 3. blend, one forward pass per frame
    starts = np.asarray(win_start)
    blended: list[dict[str, np.ndarray]] = []
    for k, t in enumerate(targets):
        sel = np.flatnonzero(track == k)
        if sel.size == 0:
            blended.append({})
            continue
        d = {f: blend_windows(getattr(sv, f)[sel], starts[sel], len(t))
             for f in _FIELDS if f != "betas"}  # fmt: skip
        d["betas"] = np.broadcast_to(sv.betas[sel[0]], (len(t), sv.betas.shape[-1]))
        blended.append(d)
    live = [k for k in range(len(targets)) if blended[k]]
    allv = FitVariables(**{f: jnp.asarray(np.concatenate([blended[k][f] for k in live]), dtype)
                           for f in _FIELDS})  # fmt: skip
    out = _outputs(problem, allv, with_vertices)
    pos = 0
    for k in live:
        n = len(targets[k])
        r = {f"var_{f}": blended[k][f] for f in _FIELDS}
        r.update({key: val[pos : pos + n] for key, val in out.items()})
        r.update({f"init_{f}": init[k][f] for f in _FIELDS})
        r["betas"] = np.asarray(blended[k]["betas"][0])
        r["missing"] = ~seen[k]
        r["stage_losses"] = losses[track == k]
        results[k] = r
        pos += n
    return results
