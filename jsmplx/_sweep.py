"""Sensitivity of the fit to the objective's weights (SMPL-X supplementary, Fig. A.7).

Each λ of the schedule is scaled separately by ``1 + f`` for a few factors ``f`` in
[−25 %, +25 %] (in every stage at once); the perturbed schedules are stacked on a leading
weight axis and fitted as **one** compiled program, a ``jax.vmap`` of the per-row fit of
:func:`jsmplx._fit.fit_rows` over (weight set, row) pairs (the schedule is traced, so nothing
recompiles per weight set). The result is the relative change of the mean v2v error against the
unperturbed schedule, per λ and factor; the paper reports changes under 6 %.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from . import evaluate as _ev
from ._fit import FitOptions, FitResult, _fit_one, _needs_flip, initial_orientations, prepare_frames
from ._fit import self_collision as _self_collision
from ._model import SMPLXModel
from ._objective import (
    BodyPrior,
    FitProblem,
    FrameData,
    StageWeights,
    default_schedule,
    make_problem,
)

__all__ = [
    "SWEEP_LEAVES",
    "DEFAULT_FACTORS",
    "WeightSweep",
    "perturbed_schedules",
    "sweep_rows",
    "SweepResult",
    "run_sweep",
    "plot_sensitivity",
]

#: The λ a sweep perturbs by default: every leaf of :class:`StageWeights`.
SWEEP_LEAVES: tuple[str, ...] = tuple(f.name for f in dataclasses.fields(StageWeights))
#: Relative perturbations of each λ (Fig. A.7 spans −25 % … +25 %).
DEFAULT_FACTORS: tuple[float, ...] = (-0.25, -0.125, 0.125, 0.25)


@dataclasses.dataclass(frozen=True)
class WeightSweep:
    """Stacked schedules (every leaf gets a leading axis ``W``) and what each one is:
    ``labels[k] = (leaf, factor)``; ``labels[0] = ("base", 0.0)`` is the unperturbed schedule."""

    schedules: StageWeights
    labels: tuple[tuple[str, float], ...]

    @property
    def size(self) -> int:
        """Number of weight sets ``W``."""
        return len(self.labels)


def perturbed_schedules(
    base: StageWeights,
    factors: Sequence[float] = DEFAULT_FACTORS,
    leaves: Sequence[str] | None = None,
) -> WeightSweep:
    """The base schedule and, for each leaf λ in ``leaves`` and each ``f`` in ``factors``, a
    copy with ``λ ← (1 + f) λ`` in every stage (the other λ unchanged), stacked along a new
    leading axis. Leaves that are zero in every stage are skipped by default (scaling them
    changes nothing), as is the exact factor 0. Host-side; the result feeds :func:`sweep_rows`.
    """
    names = [f.name for f in dataclasses.fields(StageWeights)]
    if leaves is None:
        leaves = [n for n in SWEEP_LEAVES if np.any(np.asarray(getattr(base, n)) != 0)]
    for leaf in leaves:
        if leaf not in names:
            raise ValueError(f"unknown weight {leaf!r}; expected one of {names}")
    sets = [base]
    labels: list[tuple[str, float]] = [("base", 0.0)]
    for leaf in leaves:
        for f in factors:
            if f == 0:
                continue
            scaled = getattr(base, leaf) * jnp.asarray(1.0 + f, getattr(base, leaf).dtype)
            sets.append(eqx.tree_at(lambda w, leaf=leaf: getattr(w, leaf), base, scaled))
            labels.append((leaf, float(f)))
    stacked = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *sets)
    return WeightSweep(schedules=stacked, labels=tuple(labels))


@eqx.filter_jit
def sweep_rows(
    problem: FitProblem,
    schedules: StageWeights,
    data: FrameData,
    orient0: Float[Array, "R 3"],
    opts: FitOptions = FitOptions(),  # noqa: B008 (frozen dataclass)
) -> FitResult:
    """Fit every row under every weight set in one compiled program: ``jax.vmap`` of the
    per-row procedure of :func:`jsmplx._fit.fit_rows` over the ``W × R`` pairs (weight set,
    row), the schedule batched along with the rows. Every leaf of the result gets leading axes
    ``(W, R)``. This is ``vmap`` over the weight axis of ``vmap`` over the rows, flattened into
    one ``vmap``: the nested form crashes XLA's CPU algebraic simplifier (jax 0.10.2) on the
    full fit. Static: ``opts`` (set its ``collision_start`` and ``face_free_stages`` from the
    base schedule; the perturbations keep zero weights zero) and the model's counts; traced:
    the weights, the data."""
    w = jax.tree_util.tree_leaves(schedules)[0].shape[0]
    r = orient0.shape[0]
    rep_w = lambda x: jnp.repeat(x, r, axis=0)  # noqa: E731  (weight set k for rows k*R … k*R+R-1)
    rep_r = lambda x: jnp.tile(x, (w,) + (1,) * (x.ndim - 1))  # noqa: E731
    flat = jax.vmap(_fit_one, in_axes=(None, 0, 0, 0, None))(
        problem,
        jax.tree_util.tree_map(rep_w, schedules),
        jax.tree_util.tree_map(rep_r, data),
        rep_r(orient0),
        opts,
    )
    return jax.tree_util.tree_map(lambda x: x.reshape((w, r) + x.shape[1:]), flat)


@dataclasses.dataclass(frozen=True)
class SweepResult:
    """Outcome of :func:`run_sweep`: per weight set and person ``v2v`` (input units, after the
    similarity Procrustes alignment of the vertices), ``pa_mpjpe`` (on the body + hands + face
    joints), final ``loss`` and ``collisions``; ``relative`` maps each leaf to
    ``[(factor, relative change of the mean v2v), …]``; ``base_vertices`` ``(P, V, 3)`` the
    meshes fitted with the unperturbed schedule."""

    labels: tuple[tuple[str, float], ...]
    v2v: np.ndarray
    pa_mpjpe: np.ndarray
    loss: np.ndarray
    collisions: np.ndarray
    relative: dict[str, list[tuple[float, float]]]
    seconds: float
    base_vertices: np.ndarray | None = None

    @property
    def max_abs_relative(self) -> float:
        """Largest |relative change| over all λ and factors (Fig. A.7 reports < 0.06)."""
        vals = [abs(r) for rows in self.relative.values() for _, r in rows]
        return max(vals) if vals else 0.0

    def table(self, digits: int = 2) -> str:
        """Markdown table: one row per λ, one column per factor, relative v2v change in %."""
        factors = sorted({f for rows in self.relative.values() for f, _ in rows})
        head = ["λ"] + [f"{f * 100:+.1f} %" for f in factors]
        lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        for leaf, rows in self.relative.items():
            d = dict(rows)
            lines.append(
                "| "
                + " | ".join(
                    [leaf] + [f"{d[f] * 100:+.{digits}f}" if f in d else "–" for f in factors]
                )
                + " |"
            )
        return "\n".join(lines)


def _relative(
    labels: Sequence[tuple[str, float]], err: np.ndarray
) -> dict[str, list[tuple[float, float]]]:
    mean = np.nanmean(err, axis=-1)
    base = mean[0]
    out: dict[str, list[tuple[float, float]]] = {}
    for k, (leaf, f) in enumerate(labels):
        if k == 0:
            continue
        out.setdefault(leaf, []).append((f, float((mean[k] - base) / base)))
    return out


def run_sweep(
    model: SMPLXModel,
    targets: Float[np.ndarray, "P T 3"],
    image_sizes: Float[np.ndarray, "P 2"],
    gt_vertices: Float[np.ndarray, "P V 3"],
    gt_joints: Float[np.ndarray, "P J 3"] | None = None,
    *,
    prior: BodyPrior,
    focal_lengths: Sequence[float] | float = 5000.0,
    schedule: StageWeights | None = None,
    options: FitOptions = FitOptions(),  # noqa: B008 (frozen dataclass)
    factors: Sequence[float] = DEFAULT_FACTORS,
    leaves: Sequence[str] | None = None,
    problem: FitProblem | None = None,
) -> SweepResult:
    """The Fig. A.7 sweep on ``P`` persons with known ground truth (numpy in and out).

    Builds :func:`perturbed_schedules` of ``schedule`` (default: the SMPLify-X schedule),
    prepares the rows as :func:`jsmplx._fit.fit` does (orientation-flip rows included, the
    lower final loss kept per weight set and person), runs :func:`sweep_rows` once and scores
    every fit by :func:`jsmplx.evaluate.v2v`. With ``options.use_collision`` the collision set-up
    of the model is built and λ_C is swept too.
    """
    import time

    targets = np.asarray(targets, np.float64)
    p = targets.shape[0]
    dtype = np.dtype(model.v_template.dtype)
    if schedule is None:
        schedule = default_schedule(dtype)
    if problem is None:
        coll = _self_collision(model) if options.use_collision else None
        problem = make_problem(model, prior, collision=coll)
    if not options.use_collision and leaves is None:
        leaves = [
            n
            for n in SWEEP_LEAVES
            if n != "collision" and np.any(np.asarray(getattr(schedule, n)) != 0)
        ]
    opts = options.for_schedule(schedule)
    sweep = perturbed_schedules(schedule, factors, leaves)
    sizes = np.broadcast_to(np.asarray(image_sizes, np.float64), (p, 2))
    focal = np.broadcast_to(np.asarray(focal_lengths, np.float64), (p,))
    flip = _needs_flip(np.where(np.isfinite(targets), targets, 0.0), opts.flip_threshold)
    rows = list(range(p)) + [i for i in range(p) if flip[i]]
    orient = np.stack(
        [initial_orientations(False)] * p + [initial_orientations(True)] * int(flip.sum())
    )
    data, _ = prepare_frames(targets[rows], sizes[rows], focal[rows], dtype)
    t0 = time.perf_counter()
    res = sweep_rows(problem, sweep.schedules, data, jnp.asarray(orient, dtype), opts)
    res = jax.tree_util.tree_map(np.asarray, jax.block_until_ready(res))
    seconds = time.perf_counter() - t0
    loss = np.where(np.isfinite(res.loss), res.loss, np.inf)  # (W, rows)
    keep = np.tile(np.arange(p), (sweep.size, 1))
    for k, i in enumerate(rows[p:], start=p):
        better = loss[:, k] < loss[:, i]
        keep[better, i] = k
    take = lambda x: np.take_along_axis(x, keep.reshape(keep.shape + (1,) * (x.ndim - 2)), 1)  # noqa: E731
    verts, joints = take(res.vertices), take(res.joints)
    gv = np.asarray(gt_vertices, np.float64)[None]
    err_v = _ev.v2v(verts, np.broadcast_to(gv, verts.shape))
    if gt_joints is not None:
        idx = _ev.part_joint_indices(model.kind, model.use_face_contour)["all"]
        # ground truth in the same layout; extra trailing joints (a face contour) are unused
        pj = joints[..., idx, :]
        gj = np.broadcast_to(np.asarray(gt_joints, np.float64)[None][..., idx, :], pj.shape)
        err_j = _ev.pa_mpjpe(pj, gj)
    else:
        err_j = np.full(err_v.shape, np.nan)
    return SweepResult(
        labels=sweep.labels,
        v2v=err_v,
        pa_mpjpe=err_j,
        loss=take(loss[..., None])[..., 0],
        collisions=take(np.asarray(res.collisions)[..., None])[..., 0],
        relative=_relative(sweep.labels, err_v),
        seconds=seconds,
        base_vertices=verts[0],
    )


def plot_sensitivity(result: SweepResult, ax: Any = None, title: str | None = None) -> Any:
    """Fig. A.7: relative change of the mean v2v error (%) against the perturbation of each λ
    (%), one line per λ, the ±6 % band of the paper shaded. Returns the matplotlib axes."""
    import matplotlib.pyplot as plt

    if ax is None:
        _, ax = plt.subplots(figsize=(6.0, 4.0))
    for leaf, rows in result.relative.items():
        pts = sorted([(0.0, 0.0), *rows])
        ax.plot([100 * f for f, _ in pts], [100 * r for _, r in pts], marker="o", label=leaf)
    ax.axhspan(-6, 6, color="0.9", zorder=0, label="±6 % (paper)")
    ax.axhline(0.0, color="0.5", lw=0.8)
    ax.set_xlabel("perturbation of λ (%)")
    ax.set_ylabel("relative change of v2v error (%)")
    ax.set_title(title or "Sensitivity of the fit to each weight (Fig. A.7)")
    ax.legend(fontsize="small", ncol=2)
    return ax
