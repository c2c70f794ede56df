"""The SMPLify-X fitting procedure, batched over persons and sharded over devices.

For every person row: guess the camera depth from the torso (camera initialisation), solve the
camera stage (translation and global orientation on the four torso keypoints), then the five
annealing stages of REFERENCE §6, each one L-BFGS solve of :func:`jsmplx._objective.objective`.
Rows are independent: the whole procedure is written for one row and ``jax.vmap``-ped; persons
whose shoulders are close in 2D get a second row with the body turned by π about y, and the
row with the lower final loss is kept (supplementary §3, orientation flip).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec
from jaxtyping import Array, Float

from . import _backend
from . import collision as _collision
from ._camera import estimate_depth
from ._forward import forward
from ._model import SMPLXModel
from ._objective import (
    BodyPrior,
    FitProblem,
    FitVariables,
    FrameData,
    StageWeights,
    body_params,
    camera_objective,
    default_schedule,
    make_problem,
    objective,
    pair_mesh,
    stage,
)
from ._rotations import matrix_to_axis_angle, rodrigues
from ._solver import DEFAULT_METHOD, minimize
from ._subset import forward_joints

__all__ = [
    "FitOptions",
    "FitResult",
    "SelfCollision",
    "self_collision",
    "initial_orientations",
    "fit_rows",
    "fit",
    "prepare_frames",
]


@dataclasses.dataclass(frozen=True)
class FitOptions:
    """Static settings of a fit (a change recompiles).

    - ``max_iters``: L-BFGS iterations per stage without collision; ``collision_iters`` per
      stage with it (None: ``max_iters``); ``camera_iters`` for the camera stage. SMPLify-X
      runs blocks of 30 iterations, up to 30 blocks while the loss changes; the defaults
      follow the accuracy/time trade-off measured in ``benchmarks/RESULTS.md``.
    - ``method``: one of :data:`jsmplx._solver.METHODS`; ``history``: the L-BFGS memory;
      ``rtol``: the relative-loss-change stop.
    - ``flip_threshold``: 2D shoulder distance (px) under which the flipped orientation is
      also tried (``inf``: always).
    - ``use_collision``: the self-collision term from stage ``collision_start`` on (set by
      :meth:`for_schedule`; ``None``: no collision stage).
    - ``collision_every``: detection cadence. Colliding pairs are detected every
      ``collision_every`` iterations and reused in between (the L-BFGS memory restarts at
      each detection), so a collision stage runs ``ceil(collision_iters / collision_every)``
      blocks.
    """

    max_iters: int = 150
    collision_iters: int | None = 30
    camera_iters: int = 30
    method: str = DEFAULT_METHOD
    history: int = 10
    rtol: float = 1e-9
    flip_threshold: float = 25.0
    use_collision: bool = True
    collision_start: int | None = None
    collision_every: int = 30

    def for_schedule(self, schedule: StageWeights) -> FitOptions:
        """These options with ``collision_start`` set to the first stage of ``schedule`` whose
        collision weight is non-zero (host-side; the split must be static)."""
        coll = np.asarray(schedule.collision) > 0
        start = int(np.argmax(coll)) if (self.use_collision and coll.any()) else None
        return dataclasses.replace(self, collision_start=start)


class SelfCollision(eqx.Module):
    """The collision term's set-up: faces, face parts, part parents and capacities.

    ``max_collisions`` pairs are kept per mesh and ``max_vertices`` distinct corner vertices
    are posed for their penalty (:func:`jsmplx._objective.pair_mesh`); ``node_capacity``,
    ``max_pairs`` and ``max_candidates`` size the traversal buffers of
    :func:`jsmplx.collision.find_collisions` (tuned on the official face count, see
    ``benchmarks/RESULTS.md``); ``margin`` also reports pairs closer than it. Overflow of any
    buffer is reported by :meth:`detect`.
    """

    faces: Array
    face_parts: Array
    part_parents: Array
    max_collisions: int = eqx.field(static=True, default=256)
    sigma: float = eqx.field(static=True, default=1e-4)
    penalize_outside: bool = eqx.field(static=True, default=True)
    margin: float = eqx.field(static=True, default=0.0)
    max_vertices: int = eqx.field(static=True, default=512)
    node_capacity: int = eqx.field(static=True, default=12)
    max_pairs: int | None = eqx.field(static=True, default=16384)
    max_candidates: int | None = eqx.field(static=True, default=4096)

    def _find(
        self, tris: Array, faces: Array, parts: Array, parents: Array
    ) -> tuple[Array, Array, Array]:
        return _collision.find_collisions(
            tris,
            self.max_collisions,
            faces=faces,
            face_parts=parts,
            part_parents=parents,
            margin=self.margin,
            node_capacity=self.node_capacity,
            max_pairs=self.max_pairs,
            max_candidates=self.max_candidates,
        )

    def detect(self, vertices: Float[Array, "V 3"]) -> tuple[Array, Array, Array]:
        """Colliding face pairs of the posed mesh (no gradient): ``pairs, count, overflow``.

        Under ``vmap`` the meshes are processed one after the other (``lax.map``) on CPU, where
        the batched gathers of a vmapped traversal are slower than a loop (benchmarks/RESULTS.md),
        and all at once elsewhere: :func:`jsmplx._backend.collision_batching` decides.
        """
        tris = jax.lax.stop_gradient(vertices[self.faces])

        @jax.custom_batching.custom_vmap
        def run(t, faces, parts, parents):
            return self._find(t, faces, parts, parents)

        @run.def_vmap
        def _rule(axis_size, in_batched, t, faces, parts, parents):
            if not any(in_batched):
                return self._find(t, faces, parts, parents), (False, False, False)
            args = [
                a if b else jnp.broadcast_to(a, (axis_size, *a.shape))
                for a, b in zip((t, faces, parts, parents), in_batched, strict=True)
            ]
            if _backend.collision_batching() == "vmap":  # chosen per backend (jsmplx._backend)
                return jax.vmap(self._find)(*args), (True, True, True)
            return jax.lax.map(lambda a: self._find(*a), tuple(args)), (True, True, True)

        return run(tris, self.faces, self.face_parts, self.part_parents)

    def penalty(
        self, vertices: Float[Array, "V 3"], pairs: Array | None = None
    ) -> Float[Array, ""]:
        """``E_C`` (eq. (1)–(4)) of the posed mesh on ``pairs`` (detected now when None)."""
        if pairs is None:
            tris = jax.lax.stop_gradient(vertices[self.faces])
            pairs, _, _ = self._find(tris, self.faces, self.face_parts, self.part_parents)
        tris = vertices[self.faces]
        return _collision.penetration_penalty(tris, pairs, self.sigma, self.penalize_outside)


def self_collision(
    model: SMPLXModel,
    *,
    max_collisions: int = 256,
    max_vertices: int = 512,
    sigma: float = 1e-4,
    penalize_outside: bool = True,
    margin: float = 0.0,
    segmentation: tuple[np.ndarray, np.ndarray] | None = None,
) -> SelfCollision:
    """Collision set-up of a model: face parts from the skinning weights (or a given
    ``(segm, parents)`` segmentation), parents from the kinematic tree. ``margin`` (m) also
    reports pairs closer than it, for reuse while the mesh moves between detections."""
    if segmentation is None:
        parts = _collision.face_parts_from_weights(
            np.asarray(model.faces), np.asarray(model.lbs_weights)
        )
        parents = np.asarray(model.parents)
    else:
        parts, parents = segmentation
    return SelfCollision(
        faces=model.faces,
        face_parts=jnp.asarray(parts, jnp.int32),
        part_parents=jnp.asarray(parents, jnp.int32),
        max_collisions=max_collisions,
        max_vertices=max_vertices,
        sigma=sigma,
        penalize_outside=penalize_outside,
        margin=margin,
    )


class FitResult(eqx.Module):
    """Result of one row (batched along a leading axis by :func:`fit_rows`).

    ``stage_losses[0]`` is the camera stage, ``[1:]`` the annealing stages; ``stage_start``
    the loss at the start of each stage; ``terms`` the weighted terms at the end of each
    annealing stage; ``loss`` the final objective value; ``collisions`` the number of
    colliding face pairs of the final mesh (0 without a collision set-up);
    ``collision_overflow`` whether a detection buffer overflowed during the fit.
    """

    variables: FitVariables
    body_pose: Float[Array, " 63"]
    full_pose: Float[Array, " P"]
    joints: Float[Array, "N 3"]
    vertices: Float[Array, "V 3"]
    stage_losses: Float[Array, " S1"]
    stage_start: Float[Array, " S1"]
    stage_steps: Array
    terms: dict[str, Array]
    loss: Float[Array, ""]
    init_depth: Float[Array, ""]
    collisions: Array
    collision_overflow: Array


def _pi_about(axis: int) -> np.ndarray:
    r = np.zeros(3)
    r[axis] = np.pi
    return r


def initial_orientations(flip: bool) -> np.ndarray:
    """Initial ``global_orient``: π about x (model y-up, facing +z → upright in the image,
    whose y axis points down, facing the camera), and when ``flip`` that rotation followed by π
    about the body's y axis (seen from behind)."""
    base = np.asarray(rodrigues(jnp.asarray(_pi_about(0))))
    if not flip:
        return _pi_about(0)
    rot = base @ np.asarray(rodrigues(jnp.asarray(_pi_about(1))))
    return np.asarray(matrix_to_axis_angle(jnp.asarray(rot)))


def _zeros_variables(problem: FitProblem, dtype: Any) -> FitVariables:
    m = problem.model
    z = lambda n: jnp.zeros((n,), dtype)  # noqa: E731
    return FitVariables(
        transl=z(3),
        global_orient=z(3),
        body=z(problem.prior.dim),
        betas=z(m.num_betas),
        expression=z(m.num_expression_coeffs),
        jaw_pose=z(3),
        leye_pose=z(3),
        reye_pose=z(3),
        left_hand_pose=z(m.hand_dim),
        right_hand_pose=z(m.hand_dim),
    )


def _fit_one(
    problem: FitProblem,
    schedule: StageWeights,
    data: FrameData,
    orient0: Float[Array, " 3"],
    opts: FitOptions,
) -> FitResult:
    dt = problem.model.v_template.dtype
    v = _zeros_variables(problem, dt)
    # camera initialisation: model joints in the mean pose, torso edges (REFERENCE §6)
    params, _ = body_params(problem, v)
    rest = forward_joints(problem.joints, params)  # zero orientation and translation
    j_mean = rest[problem.joint_map[:25]]
    depth = estimate_depth(j_mean, data.keypoints[:25], data.confidence[:25], data.focal_length)
    data = eqx.tree_at(lambda d: d.init_depth, data, depth.astype(dt))
    v = eqx.tree_at(
        lambda t: (t.transl, t.global_orient),
        v,
        (jnp.stack([0.0, 0.0, depth]).astype(dt), orient0.astype(dt)),
    )

    # camera stage: translation and global orientation only
    w0 = stage(schedule, 0)

    def cam_fn(y, args):
        t, go = y
        vv = eqx.tree_at(lambda q: (q.transl, q.global_orient), v, (t, go))
        return camera_objective(vv, data, w0, problem, rest)

    (t, go), cs = minimize(
        cam_fn,
        (v.transl, v.global_orient),
        None,
        method=opts.method,
        max_steps=opts.camera_iters,
        history=opts.history,
        rtol=opts.rtol,
    )
    v = eqx.tree_at(lambda q: (q.transl, q.global_orient), v, (t, go))

    def solve(fn, v, args, steps):
        return minimize(
            fn, v, args, method=opts.method, max_steps=steps, history=opts.history, rtol=opts.rtol
        )

    def run_stages(v, weights, with_collision):
        def plain(v, w):
            fn = lambda y, args: objective(y, data, w, problem)  # noqa: E731
            y, st = solve(fn, v, None, opts.max_iters)
            return y, (st.initial_value, st.value, st.num_steps, st.aux, jnp.zeros((), bool))

        def colliding(v, w):
            fn = lambda y, pm: objective(y, data, w, problem, True, pm)  # noqa: E731
            iters = opts.max_iters if opts.collision_iters is None else opts.collision_iters
            every = max(1, min(opts.collision_every, iters))
            blocks = -(-iters // every)
            coll = problem.collision

            def detect(v):
                params, _ = body_params(problem, v)
                pairs, _, overflow = coll.detect(forward(problem.model, params).vertices)
                pm = pair_mesh(problem.model, pairs, coll.max_vertices)
                return pm, overflow | pm.overflow

            def block(v, _):
                pm, overflow = detect(v)
                y, st = solve(fn, v, pm, every)
                return y, (st.initial_value, st.value, st.num_steps, st.aux, overflow)

            y, (starts, vals, steps, aux, ovf) = jax.lax.scan(block, v, None, length=blocks)
            last = jax.tree_util.tree_map(lambda x: x[-1], aux)
            return y, (starts[0], vals[-1], jnp.sum(steps), last, jnp.any(ovf))

        return jax.lax.scan(colliding if with_collision else plain, v, weights)

    n_stages = schedule.body.shape[0]
    split = n_stages
    if opts.use_collision and problem.collision is not None and opts.collision_start is not None:
        split = min(opts.collision_start, n_stages)
    outs = []
    if split > 0:
        v, o = run_stages(v, jax.tree_util.tree_map(lambda x: x[:split], schedule), False)
        outs.append(o)
    if split < n_stages:
        v, o = run_stages(v, jax.tree_util.tree_map(lambda x: x[split:], schedule), True)
        outs.append(o)
    start, end, steps, terms, overflow = jax.tree_util.tree_map(
        lambda *xs: jnp.concatenate(xs), *outs
    )

    params, pose63 = body_params(problem, v)
    out = forward(problem.model, params)
    if problem.collision is not None:
        n_coll = problem.collision.detect(out.vertices)[1]
    else:
        n_coll = jnp.zeros((), jnp.int32)
    return FitResult(
        variables=v,
        body_pose=pose63,
        full_pose=out.full_pose,
        joints=out.joints,
        vertices=out.vertices,
        stage_losses=jnp.concatenate([cs.value[None], end]),
        stage_start=jnp.concatenate([cs.initial_value[None], start]),
        stage_steps=jnp.concatenate([cs.num_steps[None], steps]),
        terms=terms,
        loss=end[-1],
        init_depth=depth,
        collisions=n_coll,
        collision_overflow=jnp.any(overflow),
    )


@eqx.filter_jit
def fit_rows(
    problem: FitProblem,
    schedule: StageWeights,
    data: FrameData,
    orient0: Float[Array, "R 3"],
    opts: FitOptions = FitOptions(),
) -> FitResult:
    """Fit a batch of rows: ``vmap`` of the per-row procedure (camera init, camera stage, the
    stages of ``schedule``). ``data`` and ``orient0`` carry a leading row axis; ``problem`` and
    ``schedule`` are shared. Traced: all arrays (the schedule too, so weight sweeps reuse the
    program); static: ``opts``, the model's counts and the number of stages. Rows are
    independent and frozen once converged, so the batched result equals per-row fits."""
    return jax.vmap(_fit_one, in_axes=(None, None, 0, 0, None))(
        problem, schedule, data, orient0, opts
    )


def prepare_frames(
    targets: Float[np.ndarray, "R T 3"],
    image_sizes: Float[np.ndarray, "R 2"],
    focal_lengths: Float[np.ndarray, " R"] | float = 5000.0,
    dtype: Any = np.float32,
) -> tuple[FrameData, np.ndarray]:
    """Host-side clean-up of keypoint targets ``(x, y, confidence)`` per row.

    Non-finite values and negative confidences get confidence 0 (and position 0), so one bad
    point cannot turn a row into NaN. Returns the :class:`FrameData` batch and a ``valid`` flag
    per row (some keypoint with positive confidence).
    """
    t = np.array(targets, dtype=np.float64)
    bad = ~np.isfinite(t).all(-1) | (t[..., 2] < 0)
    t[bad] = 0.0
    valid = (t[..., 2] > 0).any(-1)
    sizes = np.asarray(image_sizes, np.float64).reshape(-1, 2)
    r = t.shape[0]
    f = np.broadcast_to(np.asarray(focal_lengths, np.float64), (r,))
    data = FrameData(
        keypoints=jnp.asarray(t[..., :2], dtype),
        confidence=jnp.asarray(t[..., 2], dtype),
        focal_length=jnp.asarray(f, dtype),
        center=jnp.asarray(sizes / 2.0, dtype),
        image_height=jnp.asarray(sizes[:, 1], dtype),
        init_depth=jnp.zeros((r,), dtype),
    )
    return data, valid


def _needs_flip(targets: np.ndarray, threshold: float) -> np.ndarray:
    rs, ls = targets[:, 2], targets[:, 5]  # RShoulder, LShoulder
    seen = (rs[:, 2] > 0) & (ls[:, 2] > 0)
    dist = np.linalg.norm(rs[:, :2] - ls[:, :2], axis=-1)
    return seen & (dist < threshold)


def _shard(tree: Any, rows: int) -> Any:
    n = jax.local_device_count()  # this process's devices (several processes: jsmplx._data)
    if n <= 1 or rows % n:
        return tree
    mesh = Mesh(np.asarray(jax.local_devices()), ("batch",))
    sharding = NamedSharding(mesh, PartitionSpec("batch"))
    return jax.device_put(tree, sharding)


def fit(
    model: SMPLXModel,
    targets: Float[np.ndarray, "P T 3"],
    image_sizes: Float[np.ndarray, "P 2"],
    *,
    prior: BodyPrior,
    focal_lengths: Sequence[float] | float = 5000.0,
    schedule: StageWeights | None = None,
    options: FitOptions = FitOptions(),
    collision: SelfCollision | None = None,
    batch_size: int | None = None,
    problem: FitProblem | None = None,
) -> dict[str, Any]:
    """Fit SMPL-X to the keypoints of ``P`` persons (numpy in, numpy out; no files).

    ``targets`` are the 118 / 135 SMPLify-X targets ``(x, y, confidence)`` per person
    (:func:`jsmplx.openpose.keypoints_to_targets`), ``image_sizes`` ``(W, H)``. Rows are
    grouped into batches of ``batch_size`` (padded, so one program serves every batch) and the
    batch axis is sharded over all devices. Returns a dict of numpy arrays with a leading
    person axis: the fitted variables, ``body_pose`` (63), ``full_pose``, ``joints``,
    ``vertices``, ``stage_losses``, ``loss``, ``flipped`` and ``valid``.
    """
    targets = np.asarray(targets, np.float64)
    p = targets.shape[0]
    if problem is None:
        if collision is None and options.use_collision:
            collision = self_collision(model)
        problem = make_problem(model, prior, collision=collision if options.use_collision else None)
    if schedule is None:
        schedule = default_schedule(model.v_template.dtype)
    options = options.for_schedule(schedule)
    dtype = np.dtype(model.v_template.dtype)
    sizes = np.broadcast_to(np.asarray(image_sizes, np.float64), (p, 2))
    focal = np.broadcast_to(np.asarray(focal_lengths, np.float64), (p,))
    clean = np.where(np.isfinite(targets), targets, 0.0)
    flip = _needs_flip(clean, options.flip_threshold)
    rows = list(range(p)) + [i for i in range(p) if flip[i]]
    orient = (
        np.stack([initial_orientations(False)] * p + [initial_orientations(True)] * int(flip.sum()))
        if p
        else np.zeros((0, 3))
    )
    data, valid = prepare_frames(targets[rows], sizes[rows], focal[rows], dtype)
    n = len(rows)
    bs = batch_size or n
    bs = max(1, bs)
    chunks = []
    for s in range(0, n, bs):
        idx = np.arange(s, min(s + bs, n))
        pad = np.concatenate([idx, np.full(bs - idx.size, idx[0])])
        d = jax.tree_util.tree_map(lambda x, pad=pad: x[pad], data)
        o = jnp.asarray(orient[pad], dtype)
        d, o = _shard((d, o), bs)
        res = fit_rows(problem, schedule, d, o, options)
        chunks.append(jax.tree_util.tree_map(lambda x, k=idx.size: np.asarray(x)[:k], res))
    res = jax.tree_util.tree_map(lambda *xs: np.concatenate(xs), *chunks)
    keep = np.arange(p)
    loss = np.where(np.isfinite(res.loss), res.loss, np.inf)
    flipped = np.zeros(p, bool)
    for k, i in enumerate(rows[p:], start=p):
        if loss[k] < loss[i]:
            keep[i] = k
            flipped[i] = True
    pick = lambda x: x[keep]  # noqa: E731
    out = {
        f"var_{f.name}": pick(getattr(res.variables, f.name))
        for f in dataclasses.fields(res.variables)
    }
    out.update(
        body_pose=pick(res.body_pose),
        full_pose=pick(res.full_pose),
        joints=pick(res.joints),
        vertices=pick(res.vertices),
        stage_losses=pick(res.stage_losses),
        stage_start=pick(res.stage_start),
        stage_steps=pick(res.stage_steps),
        terms={k: pick(v) for k, v in res.terms.items()},
        loss=pick(res.loss),
        init_depth=pick(res.init_depth),
        collisions=pick(res.collisions),
        collision_overflow=pick(res.collision_overflow),
        flipped=flipped,
        valid=valid[:p],
    )
    return out
