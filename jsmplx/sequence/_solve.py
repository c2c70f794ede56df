"""The sequence objective and its window solver: one shape per track, temporal coherence.

For a window of ``W`` consecutive frames of one track the objective is

``E_seq = Σ_t E_frame(v_t, β; x_t) + E_T(J_{1..W}, θ_{1..W}, τ_{1..W})``

with ``E_frame`` the SMPLify-X stage objective of one frame (reprojection and priors,
REFERENCE §6; no self-collision term) evaluated with the window's shared shape ``β``, and
``E_T`` the temporal terms of :mod:`jsmplx.sequence._temporal`. Frames without a detection have
zero confidences, so only the priors and ``E_T`` act there: the temporal terms fill them in.

Solver (:func:`solve_windows`): the windows of all tracks overlap by ``W − stride`` frames and
are solved in one compiled program (the frames of a window batched by ``vmap``, the windows
of all tracks one after the other by ``lax.map``), warm-started from per-frame fits, through
the same stages as the per-frame fit. After each stage but the last the shape of every track
is set to the mean of its windows' shapes; the last stage keeps it fixed, so the track has
exactly one ``β``. The frames are then blended across windows with triangular weights
(:func:`blend_windows`).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from .._objective import (
    FitProblem,
    FitVariables,
    FrameData,
    StageWeights,
    body_params,
    data_term,
    prior_terms,
    with_decoder_weights,
)
from .._solver import DEFAULT_METHOD, minimize
from .._subset import forward_joints
from ._temporal import TemporalWeights, temporal_terms

__all__ = [
    "SequenceVariables",
    "SequenceOptions",
    "frame_variables",
    "sequence_objective",
    "solve_windows",
    "window_starts",
    "blend_windows",
]

_FRAME_FIELDS = ("transl", "global_orient", "body", "expression", "jaw_pose", "leye_pose",
                 "reye_pose", "left_hand_pose", "right_hand_pose")  # fmt: skip

#: The skeleton joints (pelvis … right wrist) of the joint terms.
BODY_JOINTS = 22


class SequenceVariables(eqx.Module):
    """The variables of one window: the shape ``betas`` shared by all frames, and the other
    :class:`jsmplx.FitVariables` fields with a leading frame axis ``W``."""

    betas: Float[Array, " B"]
    transl: Float[Array, "W 3"]
    global_orient: Float[Array, "W 3"]
    body: Float[Array, "W D"]
    expression: Float[Array, "W E"]
    jaw_pose: Float[Array, "W 3"]
    leye_pose: Float[Array, "W 3"]
    reye_pose: Float[Array, "W 3"]
    left_hand_pose: Float[Array, "W H"]
    right_hand_pose: Float[Array, "W H"]


@dataclasses.dataclass(frozen=True)
class SequenceOptions:
    """Static settings of a sequence fit (a change recompiles).

    ``window`` frames per window, consecutive windows ``stride`` frames apart; ``init_iters``
    L-BFGS iterations per stage of the per-frame warm start (camera stage: ``min(30, ·)``) and
    ``init_hypotheses`` its starting points per frame (:func:`jsmplx.fit`'s search, the best 2
    kept after stage 3);
    ``iters`` per stage of the window solve; ``history`` the L-BFGS memory; ``max_gap`` the
    frames a track may go unseen before it ends; ``frame_rate`` written to the animation
    files.
    """

    window: int = 16
    stride: int = 12
    init_iters: int = 30
    init_hypotheses: int = 4
    iters: int = 60
    history: int = 10
    method: str = DEFAULT_METHOD
    rtol: float = 1e-9
    max_gap: int = 15
    frame_rate: float = 30.0


def frame_variables(sv: SequenceVariables) -> FitVariables:
    """The per-frame :class:`jsmplx.FitVariables` (leading axis ``W``) of a window, the shared
    shape repeated on every frame."""
    w = sv.transl.shape[0]
    return FitVariables(
        betas=jnp.broadcast_to(sv.betas, (w, *sv.betas.shape)),
        **{k: getattr(sv, k) for k in _FRAME_FIELDS},
    )


def _articulation(pose63: Array, v: FitVariables) -> Array:
    return jnp.concatenate(
        [pose63, v.jaw_pose, v.leye_pose, v.reye_pose, v.left_hand_pose, v.right_hand_pose,
         v.expression], -1)  # fmt: skip


def sequence_objective(
    sv: SequenceVariables,
    data: FrameData,
    w: StageWeights,
    tw: TemporalWeights,
    problem: FitProblem,
) -> tuple[Float[Array, ""], dict[str, Array]]:
    """``E_seq`` of the module docstring for one window and its weighted terms (summed over
    the frames). ``data`` has a leading frame axis. Static: everything static in
    ``problem``."""
    fv = frame_variables(sv)

    def one(v: FitVariables, d: FrameData) -> tuple[Array, Array, dict[str, Array]]:
        params, pose63 = body_params(problem, v)
        joints = forward_joints(problem.joints, params)
        terms = prior_terms(problem, v, pose63, w)
        terms["data"] = data_term(problem, joints, d, w)
        return joints, _articulation(pose63, v), terms

    joints, art, terms = jax.vmap(one)(fv, data)
    out = {k: jnp.sum(v) for k, v in terms.items()}
    out.update(temporal_terms(joints[:, :BODY_JOINTS], art, sv.transl, tw))
    return sum(out.values()), out


def _stage_solve(
    sv: SequenceVariables,
    data: FrameData,
    w: StageWeights,
    tw: TemporalWeights,
    problem: FitProblem,
    opts: SequenceOptions,
    fix_betas: bool,
) -> tuple[SequenceVariables, Array]:
    if fix_betas:
        betas = sv.betas
        y0 = eqx.tree_at(lambda s: s.betas, sv, jnp.zeros((0,), sv.betas.dtype))

        def fn(y: SequenceVariables, args: Any) -> Any:
            return sequence_objective(eqx.tree_at(lambda s: s.betas, y, betas), data, w, tw,
                                      problem)  # fmt: skip
    else:
        y0 = sv

        def fn(y: SequenceVariables, args: Any) -> Any:
            return sequence_objective(y, data, w, tw, problem)

    y, st = minimize(fn, y0, None, method=opts.method, max_steps=opts.iters,
                     history=opts.history, rtol=opts.rtol)  # fmt: skip
    if fix_betas:
        y = eqx.tree_at(lambda s: s.betas, y, betas)
    return y, st.value


def _track_mean(betas: Array, weight: Array, track: Array, n_tracks: int) -> Array:
    num = jax.ops.segment_sum(betas * weight[:, None], track, n_tracks)
    den = jax.ops.segment_sum(weight, track, n_tracks)
    mean = num / jnp.maximum(den, 1e-12)[:, None]
    return mean[track]


@eqx.filter_jit
def solve_windows(
    problem: FitProblem,
    schedule: StageWeights,
    tw: TemporalWeights,
    data: FrameData,
    sv0: SequenceVariables,
    track: Int[Array, " N"],
    n_tracks: int,
    opts: SequenceOptions = SequenceOptions(),
) -> tuple[SequenceVariables, Float[Array, "N S"]]:
    """Solve ``N`` windows (leading axis of ``data`` and ``sv0``; ``track`` the track of each
    window) through the stages of ``schedule`` (module docstring). Between stages each
    track's shape is the mean of its windows' (weighted by their detected frames); the last
    stage keeps it fixed. Returns the windows' variables and the loss after each stage.
    Traced: all arrays (the weights too); static: ``n_tracks``, ``opts``, the number of
    stages and the shapes."""
    problem = with_decoder_weights(problem)
    seen = jnp.sum(jnp.any(data.confidence > 0, -1), -1).astype(sv0.betas.dtype) + 1e-3
    n_stages = schedule.body.shape[0]

    def free(sv: SequenceVariables, w: StageWeights, fix: bool) -> tuple[SequenceVariables, Array]:
        run = lambda a: _stage_solve(a[0], a[1], w, tw, problem, opts, fix)  # noqa: E731
        # windows one after the other (each window's frames are batched): the XLA CPU
        # compiler of jax 0.10.2 rejects the vmap of the forward pass's batched rotation
        # products nested in a vmap over windows (HLO verifier: dot shape mismatch)
        return jax.lax.map(run, (sv, data))

    def stage(sv: SequenceVariables, w: StageWeights) -> tuple[SequenceVariables, Array]:
        sv, loss = free(sv, w, False)
        sv = eqx.tree_at(lambda s: s.betas, sv, _track_mean(sv.betas, seen, track, n_tracks))
        return sv, loss

    head = jax.tree_util.tree_map(lambda x: x[: n_stages - 1], schedule)
    sv, losses = jax.lax.scan(stage, sv0, head)
    last = jax.tree_util.tree_map(lambda x: x[n_stages - 1], schedule)
    sv, loss = free(sv, last, True)
    return sv, jnp.concatenate([losses.T, loss[:, None]], axis=1)


def window_starts(length: int, window: int, stride: int) -> np.ndarray:
    """First frames of the windows covering ``length`` frames: ``0, stride, 2·stride, …``
    and a last window ending at the last frame (one window when ``length ≤ window``)."""
    if length <= window:
        return np.zeros(1, int)
    starts = list(range(0, length - window + 1, stride))
    if starts[-1] != length - window:
        starts.append(length - window)
    return np.asarray(starts, int)


def blend_windows(
    values: Float[np.ndarray, "N W *rest"],
    starts: Int[np.ndarray, " N"],
    length: int,
) -> np.ndarray:
    """Blend overlapping window estimates of ``length`` frames: frame ``t`` is the weighted
    mean of the windows covering it, window frame ``i`` weighted ``min(i + 1, W − i)``
    (triangular, highest in the middle of a window). Host-side numpy."""
    n, w = values.shape[:2]
    wt = np.minimum(np.arange(w) + 1, w - np.arange(w)).astype(np.float64)
    acc = np.zeros((length, *values.shape[2:]))
    tot = np.zeros(length)
    for k in range(n):
        idx = starts[k] + np.arange(w)
        ok = idx < length
        shape = (-1,) + (1,) * (values.ndim - 2)
        acc[idx[ok]] += wt[ok].reshape(shape) * values[k][ok]
        tot[idx[ok]] += wt[ok]
    return acc / tot.reshape((-1,) + (1,) * (values.ndim - 2))
