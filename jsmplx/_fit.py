"""The SMPLify-X fitting procedure, batched over persons and sharded over devices.

For every row: guess the camera depth from the torso (camera initialisation), solve the
camera stage (translation and global orientation on the four torso keypoints), then the five
annealing stages of REFERENCE §6, each an L-BFGS solve of :func:`jsmplx._objective.objective`
run until its relative loss change is below the tolerance (or a cap is reached).

Every person gets ``K`` starting hypotheses (:data:`HYPOTHESES`: the front/back flip of
supplementary §3, tilts forward and back, turns about the vertical axis, everyday pose
archetypes and fixed latent draws) as rows of one ``vmap``; after ``prune_after`` annealing
stages the ``M`` rows with the lowest loss go on, and the lowest final objective wins. Persons
are fitted in fixed chunks (``FitOptions.chunk``, default 1: one person per compiled call), so
each runs the same compiled program whatever the batch size; with one person per chunk the
result is bit-for-bit the same alone, padded or in any batch.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, PartitionSpec
from jaxtyping import Array, Float

from . import _backend
from . import collision as _collision
from ._camera import estimate_depth
from ._export import call_fit_program, replicate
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
    model_points,
    objective,
    pair_mesh,
    stage,
    with_decoder_weights,
    without_face,
)
from ._rotations import (
    host_axis_angle,
    host_quaternion,
    host_quaternion_product,
    matrix_to_axis_angle,
    rodrigues,
)
from ._solver import DEFAULT_METHOD, LBFGSMemory, SolveStats, _ravel, minimize, minimize_stages
from ._subset import pose_feature

__all__ = [
    "FitOptions",
    "FitResult",
    "SelfCollision",
    "self_collision",
    "initial_orientations",
    "HYPOTHESES",
    "Hypotheses",
    "make_hypotheses",
    "fit_rows",
    "fit_persons",
    "fit",
    "prepare_frames",
]


@dataclasses.dataclass(frozen=True)
class FitOptions:
    """Static settings of a fit (a change recompiles).

    - Stopping: every stage runs until its relative loss change over the last ``window``
      L-BFGS iterations is ≤ ``rtol`` (the reference's ``ftol`` test, never below a few
      machine epsilons of the loss, :data:`jsmplx._solver.RESOLUTION_ULPS`, so it means the
      same in float32 and float64), or its cap is spent: ``max_iters`` per stage without
      collision, ``collision_iters`` per collision stage (None: ``max_iters``),
      ``camera_iters`` for the camera stage. Caps are a safety net; ``FitResult.stage_capped``
      says where one was hit. Defaults measured in ``benchmarks/RESULTS.md`` ("Hypotheses").
    - Search: ``hypotheses`` starting points per person (the first K of :data:`HYPOTHESES`),
      the ``keep`` lowest-loss ones continue after ``prune_after`` annealing stages (0: after
      the camera stage; the default 3 prunes before the costly collision stages: the loss
      after stage 1 did not predict the final winner, the loss after stage 3 did, see
      ``benchmarks/RESULTS.md``). ``chunk`` persons form one compiled unit of work; the default 1
      makes a person's result independent of the other persons (a person's place in a larger
      chunk changes the round-off). On the 2-core CPU larger chunks were not faster per person
      either (4 or 8 persons per call; RESULTS.md, "Where a fit's time goes"): the rows of a
      chunk run in lockstep until the slowest has stopped.
    - ``method``: one of :data:`jsmplx._solver.METHODS`; ``history``: the L-BFGS memory.
    - ``flip_threshold``: used by the row-level sweep (:mod:`jsmplx._sweep`) only: 2D
      shoulder distance (px) under which its flipped row is added.
    - ``use_collision``: the self-collision term from stage ``collision_start`` on (set by
      :meth:`for_schedule`; ``None``: no collision stage).
    - ``face_free_stages``: the number of leading annealing stages whose face keypoints weigh
      0 (set by :meth:`for_schedule`; 0: none known). Their stages without collision run
      on the problem's face-free joints model (:func:`jsmplx._objective.without_face`): the
      same objective, value and gradient, without posing the face landmarks. Like
      ``collision_start`` it must describe the schedule the options are used with (a schedule
      whose face weights are non-zero there would be fitted to placeholder landmarks).
    - ``precondition``: the first annealing stage (0-based) from which each stage is solved in
      Jacobi-scaled variables (:func:`curvature_scale`, computed at the stage's start; a
      collision stage takes it from its objective without the collision term); ``None``: no
      stage is scaled. The camera stage is never scaled.
    - ``collision_every``: detection cadence. Colliding pairs are detected every
      ``collision_every`` iterations and reused in between (the L-BFGS memory restarts at
      each detection unless ``carry_memory``); a collision stage ends after a block whose
      solve met the tolerance.
    - ``carry_memory``: each annealing stage, and each detection block of a collision stage,
      starts L-BFGS from the curvature pairs of the solve before it
      (:class:`jsmplx.LBFGSMemory`, N&W §7.2) instead of the identity; the first
      annealing stage starts from the identity (the camera stage has other variables).
      With ``method="strong_wolfe_lbfgs"`` (the default) only; other methods ignore it.
      Measured in ``benchmarks/RESULTS.md`` ("L-BFGS memory across stages").
    - ``pipeline_stages``: consecutive annealing stages without collision or scaling run in
      one loop of evaluations per row (:func:`jsmplx.minimize_stages`): a row that
      has met a stage's tolerance starts its next stage at once instead of waiting for the
      slowest row of its ``vmap`` (the hypotheses of a person). A row's arithmetic is that of
      one solve per stage, the same values up to the round-off of another compiled program;
      only the lockstep changes. ``False``: one ``lax.scan`` step per stage, each solve
      waiting for all rows. With ``method="strong_wolfe_lbfgs"`` only. Measured in
      ``benchmarks/RESULTS.md`` ("Stages pipelined per row").
    - ``decoder_weights``: a VPoser prior is decoded with its weights in both layouts
      (:func:`jsmplx._objective.with_decoder_weights`, made once per compiled fit): the same
      objective, value and derivatives, with each product of the decoder's value and
      gradient reading its matrix in stored order. ``False``: torch's ``(out, in)`` layout
      only (the baseline of the measurement in ``benchmarks/RESULTS.md``, "VPoser decoder in
      two layouts"); the results differ by round-off only.
    - ``collision_tree``: the detections use the collision set-up's fixed leaf order
      (:attr:`SelfCollision.tree`, which :func:`self_collision` builds from the rest pose) and
      refit its boxes; ``False``: they sort the faces by Morton code at every detection (the
      baseline of ``benchmarks/RESULTS.md``, "A fixed leaf order for the collision tree").
      The same pairs, in another order, so the results differ by round-off.
    - ``frozen_correctives``: within a detection block of a collision stage, the colliding
      triangles are posed with their vertices' pose correctives ``P·f(θ₀)`` (SMPL-X step 4)
      of the block's start, the pose the pairs were detected on, held fixed: only the shape
      blend and the skinning follow the iterate, and the collision term's gradient has no
      corrective part. This spares the ``486 × 3M`` corrective product and its transpose
      (``M = max_vertices``) in every evaluation of the term; the data term and the priors
      are unchanged, and every detection (like the final mesh) uses the exact full mesh. The
      same approximation in kind as reusing a block's pairs between detections. ``False``:
      the correctives follow the iterate at every evaluation, as the full-mesh term does (the
      baseline of ``benchmarks/RESULTS.md``, "Collision stages: pose correctives frozen per
      detection block", which also bounds the difference on a body with correctives). For
      a body without pose correctives (the embedded procedural body) the fits are the same
      bit for bit.
    - ``skip_empty_pairs``: a detection block in which no row of the person (the kept
      hypotheses) has a live pair skips the pair mesh's posing and penalty
      (:func:`jsmplx._objective.when_any`: the same value and gradient, 0) instead of
      evaluating its masked slots; ``False``: the slots are always evaluated (the baseline of
      ``benchmarks/RESULTS.md``, "Collision blocks without pairs skipped"). The penalty is then
      evaluated inside a loop of its own, so the fits move by round-off.
    """

    max_iters: int = 200
    collision_iters: int | None = 60
    camera_iters: int = 100
    method: str = DEFAULT_METHOD
    history: int = 10
    rtol: float = 1e-3
    window: int = 5
    flip_threshold: float = 25.0
    use_collision: bool = True
    collision_start: int | None = None
    collision_every: int = 30
    face_free_stages: int = 0
    hypotheses: int = 8
    keep: int = 2
    prune_after: int = 3
    chunk: int = 1
    precondition: int | None = None
    carry_memory: bool = True
    pipeline_stages: bool = True
    decoder_weights: bool = True
    collision_tree: bool = True
    frozen_correctives: bool = True
    skip_empty_pairs: bool = True

    def __post_init__(self) -> None:
        if self.precondition is not None and self.precondition < 0:
            raise ValueError(f"FitOptions.precondition must be None or a stage index >= 0, "
                             f"got {self.precondition}")  # fmt: skip

    def for_schedule(self, schedule: StageWeights) -> FitOptions:
        """These options with ``collision_start`` set to the first stage of ``schedule`` whose
        collision weight is non-zero and ``face_free_stages`` to the number of leading stages
        whose ``face_joints`` weight is 0 (host-side; the splits must be static)."""
        coll = np.asarray(schedule.collision) > 0
        start = int(np.argmax(coll)) if (self.use_collision and coll.any()) else None
        face = np.asarray(schedule.face_joints) != 0
        free = int(np.argmax(face)) if face.any() else face.size
        return dataclasses.replace(self, collision_start=start, face_free_stages=free)


class SelfCollision(eqx.Module):
    """The collision term's set-up: faces, face parts, part parents and capacities.

    ``max_collisions`` pairs are kept per mesh and ``max_vertices`` distinct corner vertices
    are posed for their penalty (:func:`jsmplx._objective.pair_mesh`); ``node_capacity``,
    ``max_pairs`` and ``max_candidates`` size the traversal buffers of
    :func:`jsmplx.collision.find_collisions` (tuned on the official face count, see
    ``benchmarks/RESULTS.md``); ``margin`` also reports pairs closer than it. Overflow of any
    buffer is reported by :meth:`detect`. ``part_bits``: the part masks of ``part_parents``
    packed on the host (:func:`jsmplx.collision.part_pair_bits`; :func:`self_collision` sets
    it), so that a detection does not rebuild them; ``None`` builds them in the program.
    ``tree``: a fixed leaf order of the detection's tree with its part masks
    (:func:`jsmplx.collision.leaf_tree` of the rest pose; :func:`self_collision` sets it), so
    that a detection refits the boxes instead of sorting the faces again: the same pairs, in
    another order; ``None`` sorts them at every detection.
    """

    faces: Array
    face_parts: Array
    part_parents: Array
    part_bits: Array | None = None
    tree: _collision.LeafTree | None = None
    max_collisions: int = eqx.field(static=True, default=256)
    sigma: float = eqx.field(static=True, default=1e-4)
    penalize_outside: bool = eqx.field(static=True, default=True)
    margin: float = eqx.field(static=True, default=0.0)
    max_vertices: int = eqx.field(static=True, default=512)
    node_capacity: int = eqx.field(static=True, default=12)
    max_pairs: int | None = eqx.field(static=True, default=16384)
    max_candidates: int | None = eqx.field(static=True, default=4096)

    def _operands(self) -> tuple[Array, ...]:
        """The arrays :meth:`_find` reads after the triangles: the tree's when set, else the
        faces, their parts, the part parents (and ``part_bits`` when set)."""
        if self.tree is not None:
            return tuple(jax.tree_util.tree_leaves(self.tree))
        bits = () if self.part_bits is None else (self.part_bits,)
        return (self.faces, self.face_parts, self.part_parents, *bits)

    def _find(self, tris: Array, *ops: Array) -> tuple[Array, Array, Array]:
        caps = dict(margin=self.margin, node_capacity=self.node_capacity,
                    max_pairs=self.max_pairs, max_candidates=self.max_candidates)  # fmt: skip
        if self.tree is not None:
            tree = jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(self.tree), ops)
            return _collision.find_collisions(tris, self.max_collisions, tree=tree, **caps)
        faces, parts, parents, *bits = ops
        return _collision.find_collisions(
            tris,
            self.max_collisions,
            faces=faces,
            face_parts=parts,
            part_parents=parents,
            part_bits=bits[0] if bits else None,
            **caps,
        )

    def detect(self, vertices: Float[Array, "V 3"]) -> tuple[Array, Array, Array]:
        """Colliding face pairs of the posed mesh (no gradient): ``pairs, count, overflow``.

        Under ``vmap`` the meshes are processed one after the other (``lax.map``) on CPU, where
        the batched gathers of a vmapped traversal are slower than a loop (benchmarks/RESULTS.md),
        and all at once elsewhere: :func:`jsmplx._backend.collision_batching` decides.
        """
        tris = jax.lax.stop_gradient(vertices[self.faces])

        @jax.custom_batching.custom_vmap
        def run(t, *ops):
            return self._find(t, *ops)

        @run.def_vmap
        def _rule(axis_size, in_batched, t, *ops):
            if not any(in_batched):
                return self._find(t, *ops), (False, False, False)
            if _backend.collision_batching() == "vmap":  # chosen per backend (jsmplx._backend)
                # unbatched operands (faces, parts, the tree's masks) stay unbatched: broadcast
                # to the batch, the tree's 1.5 MB would be copied per mesh
                axes = tuple(0 if b else None for b in in_batched)
                return jax.vmap(self._find, in_axes=axes)(t, *ops), (True, True, True)
            args = [
                a if b else jnp.broadcast_to(a, (axis_size, *a.shape))
                for a, b in zip((t, *ops), in_batched, strict=True)
            ]
            return jax.lax.map(lambda a: self._find(*a), tuple(args)), (True, True, True)

        return run(tris, *self._operands())

    def penalty(
        self, vertices: Float[Array, "V 3"], pairs: Array | None = None
    ) -> Float[Array, ""]:
        """``E_C`` (eq. (1)–(4)) of the posed mesh on ``pairs`` (detected now when None)."""
        if pairs is None:
            tris = jax.lax.stop_gradient(vertices[self.faces])
            pairs, _, _ = self._find(tris, *self._operands())
        tris = vertices[self.faces]
        return _collision.penetration_penalty(tris, pairs, self.sigma, self.penalize_outside)


def self_collision(
    model: SMPLXModel,
    *,
    max_collisions: int | None = None,
    max_vertices: int = 512,
    sigma: float = 1e-4,
    penalize_outside: bool = True,
    margin: float = 0.0,
    segmentation: tuple[np.ndarray, np.ndarray] | None = None,
    leaf_order: bool = True,
) -> SelfCollision:
    """Collision set-up of a model: face parts from the skinning weights (or a given
    ``(segm, parents)`` segmentation), parents from the kinematic tree. ``margin`` (m) also
    reports pairs closer than it, for reuse while the mesh moves between detections.
    ``max_collisions`` defaults to the backend's pair capacity
    (:func:`jsmplx._backend.collision_capacity`, 256), which the command line uses too.
    ``leaf_order``: the detection's tree keeps one leaf order, by body part and the rest
    pose (:func:`jsmplx.collision.leaf_tree` of the template), and only refits its boxes
    (the same pairs; ``False``: sorted by Morton code at every detection, the baseline of
    ``benchmarks/RESULTS.md``, "A fixed leaf order for the collision tree")."""
    if max_collisions is None:
        max_collisions = _backend.collision_capacity()
    if segmentation is None:
        parts = _collision.face_parts_from_weights(
            np.asarray(model.faces), np.asarray(model.lbs_weights)
        )
        parents = np.asarray(model.parents)
    else:
        parts, parents = segmentation
    tree = None
    if leaf_order:
        tree = _collision.leaf_tree(np.asarray(model.faces), np.asarray(model.v_template),
                                    np.asarray(parts), np.asarray(parents))  # fmt: skip
    return SelfCollision(
        faces=model.faces,
        face_parts=jax.device_put(np.asarray(parts, np.int32)),
        part_parents=jax.device_put(np.asarray(parents, np.int32)),
        part_bits=jax.device_put(_collision.part_pair_bits(np.asarray(parents))),
        tree=tree,
        max_collisions=max_collisions,
        max_vertices=max_vertices,
        sigma=sigma,
        penalize_outside=penalize_outside,
        margin=margin,
    )


class FitResult(eqx.Module):
    """Result of one row (batched along a leading axis by :func:`fit_rows`).

    ``stage_losses[0]`` is the camera stage, ``[1:]`` the annealing stages; ``stage_start``
    the loss at the start of each stage, ``stage_steps`` its L-BFGS iterations and
    ``stage_capped`` whether it stopped on its cap instead of its tolerance; ``terms`` the
    weighted terms at the end of each annealing stage; ``loss`` the final objective value;
    ``collisions`` the number of colliding face pairs of the final mesh (0 without a collision
    set-up); ``collision_overflow`` whether a detection buffer overflowed during the fit.
    ``hypothesis`` is the index of the winning starting point, ``hypothesis_losses`` the final
    loss of every hypothesis (inf for those pruned) and ``hypothesis_prune_losses`` the loss of
    every hypothesis where the search pruned (a row fit: one entry each).
    """

    variables: FitVariables
    body_pose: Float[Array, " 63"]
    full_pose: Float[Array, " P"]
    joints: Float[Array, "N 3"]
    vertices: Float[Array, "V 3"]
    stage_losses: Float[Array, " S1"]
    stage_start: Float[Array, " S1"]
    stage_steps: Array
    stage_capped: Array
    terms: dict[str, Array]
    loss: Float[Array, ""]
    init_depth: Float[Array, ""]
    collisions: Array
    collision_overflow: Array
    hypothesis: Array
    hypothesis_losses: Array
    hypothesis_prune_losses: Array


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


# --------------------------------------------------------------------------------------------
# Starting hypotheses
# --------------------------------------------------------------------------------------------

#: The ordered list of starting hypotheses: ``(name, turn, tilt, pose)``. ``turn`` (rad) turns the
#: upright, camera-facing body about its own vertical axis, ``tilt`` (rad) then pitches it about
#: its own left–right axis; ``pose`` names the initial body pose (``mean`` or an everyday
#: archetype of :mod:`jsmplx._posegen`, or ``sample:k`` for the ``k``-th fixed latent draw).
#: ``FitOptions.hypotheses = K`` uses the first ``K``; the order follows the measured gain of
#: each (``benchmarks/hypotheses.py``).
HYPOTHESES: tuple[tuple[str, float, float, str], ...] = (
    ("front", 0.0, 0.0, "mean"),
    ("back", np.pi, 0.0, "mean"),
    ("front, tilt +0.6", 0.0, 0.6, "mean"),
    ("front, tilt -0.6", 0.0, -0.6, "mean"),
    ("front, squat", 0.0, 0.0, "squat"),
    ("front, sit", 0.0, 0.0, "sit"),
    ("front, kneel", 0.0, 0.0, "kneel"),
    ("front, walk", 0.0, 0.0, "walk"),
    ("back, tilt +0.6", np.pi, 0.6, "mean"),
    ("back, tilt -0.6", np.pi, -0.6, "mean"),
    ("left side", np.pi / 2, 0.0, "mean"),
    ("right side", -np.pi / 2, 0.0, "mean"),
    ("front, latent draw 0", 0.0, 0.0, "sample:0"),
    ("front, latent draw 1", 0.0, 0.0, "sample:1"),
    ("back, squat", np.pi, 0.0, "squat"),
    ("back, sit", np.pi, 0.0, "sit"),
)

# _posegen archetype index of each named pose (standing, walking, sitting, squat, kneeling)
_ARCHETYPE = {"walk": 1, "sit": 3, "squat": 4, "kneel": 10}


class Hypotheses(eqx.Module):
    """``K`` starting points of one person's fit, shared by all persons: the initial
    ``global_orient`` ``(K, 3)`` and the initial body-pose variable ``(K, D)`` (a VPoser latent
    or a 63-D axis-angle pose, as the prior's variable)."""

    orient: Float[Array, "K 3"]
    body: Float[Array, "K D"]

    @property
    def size(self) -> int:
        return int(self.orient.shape[0])


def _archetype_pose(name: str) -> np.ndarray:
    from ._posegen import _ARCHE_DEG, euler_to_axis_angle

    return euler_to_axis_angle(_ARCHE_DEG[_ARCHETYPE[name]]).reshape(63)


def make_hypotheses(problem: FitProblem, k: int, dtype: Any = None) -> Hypotheses:
    """The first ``k`` entries of :data:`HYPOTHESES` for ``problem`` (host-side, no ground
    truth): the orientation ``R_x(π) · R_y(turn) · R_x(tilt)`` as axis-angle, and the pose as the
    prior's variable: VPoser latents are the encoder means of the archetype poses (``sample:i``:
    the ``i``-th of fixed draws from N(0, 0.5² I), seed 0), 63-D poses are the archetype itself
    (``sample:i`` then decodes nothing and starts from the mean pose)."""
    if not 1 <= k <= len(HYPOTHESES):
        raise ValueError(f"hypotheses must be in 1..{len(HYPOTHESES)}, got {k}")
    dt = problem.model.v_template.dtype if dtype is None else dtype
    base = host_quaternion(_pi_about(0))
    dim = problem.prior.dim
    draws = np.random.default_rng(0).normal(size=(8, dim)) * 0.5
    orients, bodies = [], []
    for _, turn, tilt, pose in HYPOTHESES[:k]:
        rot = host_quaternion_product(base, host_quaternion(np.array([0.0, turn, 0.0])))
        rot = host_quaternion_product(rot, host_quaternion(np.array([tilt, 0.0, 0.0])))
        orients.append(host_axis_angle(rot))
        if pose == "mean":
            body = np.zeros(dim)
        elif pose.startswith("sample:"):
            body = draws[int(pose[7:])] if problem.prior.kind == "vposer" else np.zeros(dim)
        else:
            aa = _archetype_pose(pose)
            if problem.prior.kind == "vposer":
                from .vposer import encode

                mean, _ = encode(problem.prior.vposer, np.asarray(aa, np.dtype(dt)))
                body = np.asarray(mean, np.float64)
            else:
                body = aa
        bodies.append(body)
    dt = jax.dtypes.canonicalize_dtype(dt)
    return Hypotheses(orient=jax.device_put(np.asarray(np.stack(orients), dt)),
                      body=jax.device_put(np.asarray(np.stack(bodies), dt)))  # fmt: skip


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


# --------------------------------------------------------------------------------------------
# One row: camera initialisation, camera stage, annealing stages
# --------------------------------------------------------------------------------------------


def _solve(
    fn: Any, y: Any, args: Any, steps: int, opts: FitOptions, scale: Any = None,
    memory: Any = None,
) -> tuple[Any, SolveStats]:  # fmt: skip
    return minimize(fn, y, args, method=opts.method, max_steps=steps, history=opts.history,
                    rtol=opts.rtol, window=opts.window, scale=scale, memory=memory)  # fmt: skip


def _empty_memory(v: FitVariables, opts: FitOptions) -> LBFGSMemory | None:
    """No curvature pairs yet (the first annealing stage starts from the identity), or None
    when ``opts.carry_memory`` is off or ``opts.method`` is not ``strong_wolfe_lbfgs`` (the
    only method that takes and returns a memory)."""
    if not opts.carry_memory or opts.method != "strong_wolfe_lbfgs":
        return None
    flat = _ravel(v)[0]
    z = jnp.zeros((opts.history, flat.shape[0]), flat.dtype)
    return LBFGSMemory(count=jnp.zeros((), jnp.int32), s=z, t=z)


#: Variables whose curvature does not set their scale (:func:`curvature_scale`): the hand PCA
#: coefficients (the stage objective is not convex in them) and the eye poses (no keypoint
#: observes them).
_UNSCALED = ("left_hand_pose", "right_hand_pose", "leye_pose", "reye_pose")


def curvature_scale(fn: Callable[[FitVariables], Array], v: FitVariables) -> FitVariables:
    """Diagonal preconditioner of one stage: ``s_i = sqrt(m / |H_ii|)`` with ``H_ii`` the exact
    diagonal of the Hessian of ``fn`` at ``v`` (one Hessian-vector product per variable,
    forward over reverse) and ``m`` the median of ``|H_ii|`` over the scaled variables (not
    :data:`_UNSCALED`). In ``z = y / s`` every scaled variable
    then has about the same curvature ``m`` (Jacobi scaling; the stage objective's diagonal
    spans about seven orders of magnitude, from the camera translation to the expression).
    :data:`_UNSCALED` variables keep ``s = 1``; a curvature below ``1e-6 m`` counts as
    ``1e-6 m``. Pure; ``jit``/``vmap``-safe (per row under ``vmap``)."""
    flat, unravel = _ravel(v)
    grad = jax.grad(lambda x: fn(unravel(x)))
    eye = jnp.eye(flat.shape[0], dtype=flat.dtype)
    d = jnp.abs(jax.vmap(lambda e: jnp.vdot(e, jax.jvp(grad, (flat,), (e,))[1]))(eye))
    names = {f.name: f.name in _UNSCALED for f in dataclasses.fields(v)}
    mask = FitVariables(**{k: np.full(np.shape(getattr(v, k)), u) for k, u in names.items()})
    fixed = np.concatenate([np.ravel(a) for a in jax.tree_util.tree_leaves(mask)])
    d = jnp.where(jnp.isfinite(d), d, 0.0)
    m = _masked_median(d, ~fixed)
    m = jnp.where(m > 0, m, 1.0)
    s = jnp.where(fixed, 1.0, jnp.sqrt(m / jnp.maximum(d, 1e-6 * m)))
    return unravel(s.astype(flat.dtype))


def _masked_median(x: Array, keep: np.ndarray) -> Array:
    n = int(np.sum(keep))
    srt = jnp.sort(jnp.where(keep, x, jnp.inf))
    return 0.5 * (srt[(n - 1) // 2] + srt[n // 2])


def _capped(st: SolveStats, steps: int) -> Array:
    return ~st.converged & (st.num_steps >= steps)


def _start_row(
    problem: FitProblem,
    schedule: StageWeights,
    data: FrameData,
    orient0: Float[Array, " 3"],
    body0: Float[Array, " D"] | None,
    opts: FitOptions,
) -> tuple[FitVariables, FrameData, tuple[Array, ...], Array]:
    """Camera initialisation (depth from the torso in the hypothesis's pose) and the camera
    stage (translation and global orientation on the four torso keypoints)."""
    dt = problem.model.v_template.dtype
    v = _zeros_variables(problem, dt)
    if body0 is not None:
        v = eqx.tree_at(lambda t: t.body, v, body0.astype(dt))
    params, _ = body_params(problem, v)
    rest = model_points(problem, params)  # zero orientation and translation
    j_mean = rest[problem.joint_map[:25]]
    depth = estimate_depth(j_mean, data.keypoints[:25], data.confidence[:25], data.focal_length)
    data = eqx.tree_at(lambda d: d.init_depth, data, depth.astype(dt))
    v = eqx.tree_at(
        lambda t: (t.transl, t.global_orient),
        v,
        (jnp.stack([0.0, 0.0, depth]).astype(dt), orient0.astype(dt)),
    )
    w0 = stage(schedule, 0)

    def cam_fn(y, args):
        t, go = y
        vv = eqx.tree_at(lambda q: (q.transl, q.global_orient), v, (t, go))
        return camera_objective(vv, data, w0, problem, rest)

    (t, go), cs = _solve(cam_fn, (v.transl, v.global_orient), None, opts.camera_iters, opts)
    v = eqx.tree_at(lambda q: (q.transl, q.global_orient), v, (t, go))
    cam = (cs.initial_value, cs.value, cs.num_steps, _capped(cs, opts.camera_iters))
    return v, data, cam, depth


def _stage_range(
    problem: FitProblem,
    schedule: StageWeights,
    data: FrameData,
    v: FitVariables,
    lo: int,
    hi: int,
    opts: FitOptions,
    memory: LBFGSMemory | None = None,
) -> tuple[FitVariables, LBFGSMemory | None, tuple[Any, ...] | None]:
    """Annealing stages ``lo … hi−1`` of one row, each run until its relative loss change over
    ``opts.window`` iterations is ≤ ``opts.rtol`` or its cap is spent. Returns the variables,
    the L-BFGS memory (``opts.carry_memory``: each solve starts from the pairs of the one
    before; else None) and per stage ``(start, end, steps, terms, overflow, capped)`` (None
    for an empty range)."""
    if hi <= lo:
        return v, memory, None

    def scale(v, w, problem, scaled):
        if not scaled:
            return None
        return curvature_scale(lambda y: objective(y, data, w, problem)[0], v)

    def keep(mem, st):
        return None if mem is None else st.memory

    def plain(vm, w, problem, scaled):
        v, mem = vm
        fn = lambda y, args: objective(y, data, w, problem)  # noqa: E731
        y, st = _solve(fn, v, None, opts.max_iters, opts, scale(v, w, problem, scaled), mem)
        capped = _capped(st, opts.max_iters)
        return (y, keep(mem, st)), (st.initial_value, st.value, st.num_steps, st.aux,
                                    jnp.zeros((), bool), capped)  # fmt: skip

    def pipeline(v, mem, ws, problem):
        # stages a … b−1 without collision or scaling in one loop per row (minimize_stages)
        fn = lambda y, args, w: objective(y, data, w, problem)  # noqa: E731
        y, st, mem = minimize_stages(fn, v, None, ws, max_steps=opts.max_iters,
                                     history=opts.history, rtol=opts.rtol, window=opts.window,
                                     memory=mem)  # fmt: skip
        capped = _capped(st, opts.max_iters)
        return (y, mem), (st.initial_value, st.value, st.num_steps, st.aux,
                          jnp.zeros(st.value.shape, bool), capped)  # fmt: skip

    def colliding(vm, w, scaled):
        v, mem = vm
        fn = lambda y, pm: objective(y, data, w, problem, True, pm)  # noqa: E731
        sc = scale(v, w, problem, scaled)  # once per stage, from the objective without collision
        cap = opts.max_iters if opts.collision_iters is None else opts.collision_iters
        every = max(1, min(opts.collision_every, cap))
        blocks = -(-cap // every)
        coll = problem.collision

        def detect(v):
            params, _ = body_params(problem, v)
            out = forward(problem.model, params)
            pairs, _, overflow = coll.detect(out.vertices)
            feature = None
            if opts.frozen_correctives:  # the pair vertices' pose correctives at the block start
                feature = pose_feature(rodrigues(out.full_pose.reshape(-1, 3)))
            pm = pair_mesh(problem.model, pairs, coll.max_vertices, feature,
                           opts.skip_empty_pairs)  # fmt: skip
            return pm, overflow | pm.overflow

        def block(v, mem):
            pm, overflow = detect(v)
            y, st = _solve(fn, v, pm, every, opts, sc, mem)
            return y, st, overflow

        # blocks run while the last one stopped on its budget (the stage has not converged
        # on its current pairs); the carry starts from zeros of the block's output structure
        def cond(c):
            k, done = c[1], c[2]
            return (k < blocks) & ~done

        def body(c):
            y, k, _, start, _, steps, _, ovf, mem = c
            y, st, o = block(y, mem)
            start = jnp.where(k == 0, st.initial_value, start)
            return (y, k + 1, st.converged, start, st.value, steps + st.num_steps, st.aux,
                    ovf | o, keep(mem, st))  # fmt: skip

        shapes = jax.eval_shape(block, v, mem)[1]
        zeros = lambda t: jax.tree_util.tree_map(lambda a: jnp.zeros(a.shape, a.dtype), t)  # noqa: E731
        init = (v, jnp.array(0), jnp.array(False), zeros(shapes.initial_value),
                zeros(shapes.value), zeros(shapes.num_steps), zeros(shapes.aux),
                jnp.array(False), mem)  # fmt: skip
        y, _, done, start, end, steps, aux, ovf, mem = jax.lax.while_loop(cond, body, init)
        return (y, mem), (start, end, steps, aux, ovf, ~done)

    split = hi
    if opts.use_collision and problem.collision is not None and opts.collision_start is not None:
        split = min(max(opts.collision_start, lo), hi)
    outs = []
    sub = lambda a, b: jax.tree_util.tree_map(lambda x: x[a:b], schedule)  # noqa: E731
    # stages without collision: those whose face keypoints weigh 0 on the face-free problem
    # (the same objective, cheaper; one scan each, so the default schedule has one copy)
    free = min(max(opts.face_free_stages, lo), split)
    nf = without_face(problem)
    pre = hi if opts.precondition is None else min(max(opts.precondition, lo), hi)
    cuts = sorted({lo, free, split, pre, hi})
    pipelined = opts.pipeline_stages and opts.method == "strong_wolfe_lbfgs"
    for a, b in zip(cuts[:-1], cuts[1:], strict=True):
        scaled = a >= pre
        if b <= split and pipelined and not scaled:
            (v, memory), o = pipeline(v, memory, sub(a, b), nf if b <= free else problem)
            outs.append(o)
            continue
        if b <= free:
            step = lambda v, w, s=scaled: plain(v, w, nf, s)  # noqa: E731
        elif b <= split:
            step = lambda v, w, s=scaled: plain(v, w, problem, s)  # noqa: E731
        else:
            step = lambda v, w, s=scaled: colliding(v, w, s)  # noqa: E731
        (v, memory), o = jax.lax.scan(step, (v, memory), sub(a, b))
        outs.append(o)
    return v, memory, jax.tree_util.tree_map(lambda *xs: jnp.concatenate(xs), *outs)


def _finish(
    problem: FitProblem,
    v: FitVariables,
    cam: tuple[Array, ...],
    stages: tuple[Any, ...],
    depth: Array,
    hypothesis: Array,
    hyp_losses: Array,
    hyp_prune: Array,
) -> FitResult:
    start, end, steps, terms, overflow, capped = stages
    params, pose63 = body_params(problem, v)
    out = forward(problem.model, params)
    if problem.collision is not None:
        n_coll = problem.collision.detect(out.vertices)[1]
    else:
        n_coll = jnp.zeros((), jnp.int32)
    c0, c1, cn, cc = cam
    return FitResult(
        variables=v,
        body_pose=pose63,
        full_pose=out.full_pose,
        joints=out.joints,
        vertices=out.vertices,
        stage_losses=jnp.concatenate([c1[None], end]),
        stage_start=jnp.concatenate([c0[None], start]),
        stage_steps=jnp.concatenate([cn[None], steps]),
        stage_capped=jnp.concatenate([cc[None], capped]),
        terms=terms,
        loss=end[-1],
        init_depth=depth,
        collisions=n_coll,
        collision_overflow=jnp.any(overflow),
        hypothesis=jnp.asarray(hypothesis, jnp.int32),
        hypothesis_losses=hyp_losses,
        hypothesis_prune_losses=hyp_prune,
    )


def _prepared(problem: FitProblem, opts: FitOptions) -> FitProblem:
    """The problem as a compiled fit uses it: with the decoder's weights copied
    (``opts.decoder_weights``) and without the collision tree when ``opts.collision_tree`` is
    off (made once per compiled fit, before its loops)."""
    if opts.decoder_weights:
        problem = with_decoder_weights(problem)
    coll = problem.collision
    if not opts.collision_tree and coll is not None and coll.tree is not None:
        problem = dataclasses.replace(problem, collision=dataclasses.replace(coll, tree=None))
    return problem


def _fit_one(
    problem: FitProblem,
    schedule: StageWeights,
    data: FrameData,
    orient0: Float[Array, " 3"],
    opts: FitOptions,
    body0: Float[Array, " D"] | None = None,
) -> FitResult:
    """One row from one starting point (orientation; body variable, default the mean pose):
    all stages, no search."""
    problem = _prepared(problem, opts)
    v, data, cam, depth = _start_row(problem, schedule, data, orient0, body0, opts)
    n = schedule.body.shape[0]
    v, _, st = _stage_range(problem, schedule, data, v, 0, n, opts, _empty_memory(v, opts))
    loss = st[1][-1]
    return _finish(problem, v, cam, st, depth, jnp.zeros((), jnp.int32), loss[None], loss[None])


@eqx.filter_jit
def fit_rows(
    problem: FitProblem,
    schedule: StageWeights,
    data: FrameData,
    orient0: Float[Array, "R 3"],
    opts: FitOptions = FitOptions(),
    body0: Float[Array, "R D"] | None = None,
) -> FitResult:
    """Fit a batch of rows, one starting point each (``orient0``; ``body0``, default the mean
    pose), without the hypothesis search:
    ``vmap`` of the per-row procedure (camera init, camera stage, the stages of ``schedule``).
    ``data`` and ``orient0`` carry a leading row axis; ``problem`` and ``schedule`` are shared.
    Traced: all arrays (the schedule too, so weight sweeps reuse the program); static:
    ``opts``, the model's counts and the number of stages. Rows are independent and frozen
    once converged; the batched program can still differ from a one-row program in
    floating-point round-off (XLA compiles each shape on its own), which :func:`fit` avoids by
    always running the same shape (:func:`fit_persons`)."""
    return jax.vmap(_fit_one, in_axes=(None, None, 0, 0, None, 0))(
        problem, schedule, data, orient0, opts, body0
    )


# --------------------------------------------------------------------------------------------
# One person: K hypotheses, pruned to the best M, the lowest final loss wins
# --------------------------------------------------------------------------------------------


def _finite(x: Array) -> Array:
    return jnp.where(jnp.isfinite(x), x, jnp.inf)


def _fit_persons_flat(
    problem: FitProblem,
    schedule: StageWeights,
    data: FrameData,
    hyp: Hypotheses,
    opts: FitOptions,
) -> FitResult:
    """Multi-hypothesis fits of ``P`` persons. Every (person, hypothesis) pair is a row; all
    rows run the camera stage and the first ``opts.prune_after`` annealing stages (one
    ``vmap`` over the ``P·K`` rows); per person the ``opts.keep`` rows with the lowest loss run
    the remaining stages (``P·M`` rows); per person the row with the lowest final objective
    wins (ties: the earlier hypothesis). No ground truth is used. The rows are one flat
    ``vmap`` (a ``vmap`` of a ``vmap`` crashes XLA's CPU simplifier on this program)."""
    problem = _prepared(problem, opts)
    k = hyp.size
    p = data.focal_length.shape[0]
    m = max(1, min(opts.keep, k))
    n = schedule.body.shape[0]
    cut = max(0, min(opts.prune_after, n - 1))
    rows = lambda x: jnp.repeat(x, k, axis=0)  # noqa: E731  (person i → rows i·K … i·K+K−1)
    d = jax.tree_util.tree_map(rows, data)
    orient = jnp.tile(hyp.orient, (p, 1))
    body = jnp.tile(hyp.body, (p, 1))
    start = jax.vmap(_start_row, in_axes=(None, None, 0, 0, 0, None))
    v, d, cam, depth = start(problem, schedule, d, orient, body, opts)
    ranged = jax.vmap(
        lambda dd, vv, lo, hi, mm: _stage_range(problem, schedule, dd, vv, lo, hi, opts, mm),
        in_axes=(0, 0, None, None, 0),
    )
    mem = jax.vmap(lambda vv: _empty_memory(vv, opts))(v)
    if cut > 0:
        v, mem, first = ranged(d, v, 0, cut, mem)
        at_prune = _finite(first[1][:, -1]).reshape(p, k)
    else:
        first = None
        at_prune = _finite(cam[1]).reshape(p, k)
    sel = jnp.argsort(at_prune, axis=1, stable=True)[:, :m]  # (P, M) hypothesis indices
    flat = (jnp.arange(p)[:, None] * k + sel).reshape(-1)  # (P·M,) row indices
    take = lambda t, i: jax.tree_util.tree_map(lambda x: x[i], t)  # noqa: E731
    v, d, mem = take(v, flat), take(d, flat), take(mem, flat)
    v, _, rest = ranged(d, v, cut, n, mem)
    final = _finite(rest[1][:, -1]).reshape(p, m)
    win = jnp.argmin(final, axis=1)  # (P,)
    win_hyp = jnp.take_along_axis(sel, win[:, None], axis=1)[:, 0]
    win_row = jnp.arange(p) * k + win_hyp  # into the P·K rows
    win_kept = jnp.arange(p) * m + win  # into the P·M rows
    if first is not None:
        rest = jax.tree_util.tree_map(
            lambda a, b: jnp.concatenate([a, b], axis=1), take(first, flat), rest
        )
    hyp_losses = jnp.full((p, k), jnp.inf, final.dtype).at[jnp.arange(p)[:, None], sel].set(final)
    finish = jax.vmap(_finish, in_axes=(None, 0, 0, 0, 0, 0, 0, 0))
    return finish(problem, take(v, win_kept), take(cam, win_row), take(rest, win_kept),
                  depth[win_row], win_hyp, hyp_losses, at_prune)  # fmt: skip


@eqx.filter_jit
def fit_persons(
    problem: FitProblem,
    schedule: StageWeights,
    data: FrameData,
    hypotheses: Hypotheses,
    opts: FitOptions = FitOptions(),
) -> FitResult:
    """Multi-hypothesis fits of ``P`` persons (:func:`_fit_persons_flat`), ``data`` with a
    leading person axis, ``hypotheses`` shared. :func:`fit` calls it on fixed chunks of
    ``opts.chunk`` persons, so every person runs the same compiled program whatever the
    user's batch size. Static: ``opts``, ``P`` and the number of hypotheses; traced: the
    rest."""
    return _fit_persons_flat(problem, schedule, data, hypotheses, opts)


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
    data, valid = _host_frames(targets, image_sizes, focal_lengths, dtype)
    return jax.device_put(data), valid


def _host_frames(
    targets: Float[np.ndarray, "R T 3"],
    image_sizes: Float[np.ndarray, "R 2"],
    focal_lengths: Float[np.ndarray, " R"] | float,
    dtype: Any,
) -> tuple[FrameData, np.ndarray]:
    """:func:`prepare_frames` with numpy arrays in the :class:`FrameData` (cast on the host:
    a cast or an index on the device is a small compiled program each, and a process loads
    every one of them from the compile cache, ~50 ms apiece on a CPU)."""
    t = np.array(targets, dtype=np.float64)
    bad = ~np.isfinite(t).all(-1) | (t[..., 2] < 0)
    t[bad] = 0.0
    valid = (t[..., 2] > 0).any(-1)
    sizes = np.asarray(image_sizes, np.float64).reshape(-1, 2)
    r = t.shape[0]
    f = np.broadcast_to(np.asarray(focal_lengths, np.float64), (r,))
    dt = jax.dtypes.canonicalize_dtype(dtype)
    data = FrameData(
        keypoints=np.asarray(t[..., :2], dt),
        confidence=np.asarray(t[..., 2], dt),
        focal_length=np.asarray(f, dt),
        center=np.asarray(sizes / 2.0, dt),
        image_height=np.asarray(sizes[:, 1], dt),
        init_depth=np.zeros((r,), dt),
    )
    return data, valid


def _needs_flip(targets: np.ndarray, threshold: float) -> np.ndarray:
    rs, ls = targets[:, 2], targets[:, 5]  # RShoulder, LShoulder
    seen = (rs[:, 2] > 0) & (ls[:, 2] > 0)
    dist = np.linalg.norm(rs[:, :2] - ls[:, :2], axis=-1)
    return seen & (dist < threshold)


@eqx.filter_jit
def _fit_persons_sharded(
    problem: FitProblem, schedule: StageWeights, data: FrameData, hyp: Hypotheses,
    opts: FitOptions, mesh: Mesh,
) -> FitResult:  # fmt: skip
    """:func:`fit_persons` on ``len(mesh.devices) · opts.chunk`` persons, each device fitting
    its own ``opts.chunk`` (``shard_map`` over the 1-D mesh ``batch``), inside one compiled,
    cached program: every person still runs the one-chunk program. (Called eagerly, outside a
    ``jit``, the ``shard_map`` was traced and compiled again at every call: about 35 s a call
    on the 2-core CPU with two host devices.)"""
    shared, static = eqx.partition((problem, schedule, hyp), eqx.is_array)

    def local(shared: Any, d: FrameData) -> FitResult:
        pr, sc, hy = eqx.combine(shared, static)
        return fit_persons(pr, sc, d, hy, opts)

    return _over_devices(local, mesh)(shared, data)


def _over_devices(local: Callable[[Any, Any], Any], mesh: Mesh) -> Callable[[Any, Any], Any]:
    """``local(shared, data)`` as one ``shard_map`` over the 1-D mesh ``batch``: ``shared``
    replicated on every device, ``data`` and the result split along their leading (person)
    axis, one chunk per device. The one place where the fit's device layout is set: the
    traced call (:func:`_fit_persons_sharded`) and the serialised one
    (:func:`jsmplx._export.call_fit_program`) both use it."""
    rep, dyn = PartitionSpec(), PartitionSpec("batch")
    return jax.shard_map(local, mesh=mesh, in_specs=(rep, dyn), out_specs=dyn, check_vma=False)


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
    keypoint_format: str | None = None,
) -> dict[str, Any]:
    """Fit SMPL-X to the keypoints of ``P`` persons (numpy in, numpy out; no files).

    ``targets`` are the 118 / 135 SMPLify-X targets ``(x, y, confidence)`` per person
    (:func:`jsmplx.openpose.keypoints_to_targets`), ``image_sizes`` ``(W, H)``. Every person
    gets ``options.hypotheses`` starting points (:data:`HYPOTHESES`), searched as described
    in :func:`_fit_person`. Persons are fitted in chunks of ``options.chunk`` (padded with
    copies), one compiled :func:`fit_persons` call per chunk, so a person's result does not
    depend on ``batch_size`` (kept for the command line; it no longer changes the program),
    on padding or on the other persons. With several local devices, ``devices × chunk``
    persons go out per call, one chunk per device (``shard_map``), the last call padded.
    When a folder for serialised programs is set (the command line sets one, see
    :mod:`jsmplx._export`), the call's program is read from it instead of being traced again.
    Returns a dict of numpy arrays with a leading person axis: the fitted variables,
    ``body_pose`` (63), ``full_pose``, ``joints``, ``vertices``, ``stage_losses``,
    ``stage_steps``, ``stage_capped`` (the stage stopped on its cap, not its tolerance),
    ``loss``, ``hypothesis`` (the winner's index), ``hypothesis_losses`` (final loss per
    hypothesis, inf where pruned), ``hypothesis_prune_losses`` (loss of every hypothesis where
    the search pruned), ``flipped`` (the winner faces away from the camera) and ``valid``.
    ``keypoint_format``: the :mod:`jsmplx.keypoints` format the targets were converted from
    (:func:`jsmplx.keypoints.to_targets`); its surface keypoints (COCO hips) are then fitted to
    their surface points (:func:`jsmplx.keypoints.format_problem`). ``None``: OpenPose BODY_25.
    """
    del batch_size
    targets = np.asarray(targets, np.float64)
    p = targets.shape[0]
    if problem is None:
        if collision is None and options.use_collision:
            collision = self_collision(model)
        problem = make_problem(model, prior, collision=collision if options.use_collision else None)
    if keypoint_format is not None:
        from .keypoints import format_problem

        problem = format_problem(problem, keypoint_format)
    if schedule is None:
        schedule = default_schedule(model.v_template.dtype)
    options = options.for_schedule(schedule)
    dtype = np.dtype(model.v_template.dtype)
    hyp = make_hypotheses(problem, options.hypotheses, dtype)
    sizes = np.broadcast_to(np.asarray(image_sizes, np.float64), (p, 2))
    focal = np.broadcast_to(np.asarray(focal_lengths, np.float64), (p,))
    data, valid = _host_frames(targets, sizes, focal, dtype)  # padded on the host below
    devices = jax.local_devices()
    problem, schedule, hyp = replicate((problem, schedule, hyp), devices)
    unit = max(1, options.chunk) * len(devices)
    chunks: list[Any] = []
    in_flight: list[tuple[Any, int]] = []  # dispatched calls not yet read back (at most 2)

    def read_back() -> None:
        res, k = in_flight.pop(0)
        chunks.append(jax.tree_util.tree_map(lambda x: np.asarray(x)[:k], res))

    for s in range(0, p, unit):
        idx = np.arange(s, min(s + unit, p))
        pad = np.concatenate([idx, np.full(unit - idx.size, idx[0])])
        d = jax.tree_util.tree_map(lambda x, pad=pad: x[pad], data)
        res = call_fit_program(problem, schedule, d, hyp, options, devices)
        # the next chunk is dispatched before this one is read back (JAX's asynchronous
        # dispatch), so the device does not wait while the host copies results out
        in_flight.append((res, idx.size))
        if len(in_flight) > 1:
            read_back()
    while in_flight:
        read_back()
    if not chunks:
        raise ValueError("fit() needs at least one person")
    res = jax.tree_util.tree_map(lambda *xs: np.concatenate(xs), *chunks)
    out = {
        f"var_{f.name}": getattr(res.variables, f.name) for f in dataclasses.fields(res.variables)
    }
    turned = np.array([abs(HYPOTHESES[int(h)][1]) > np.pi / 2 for h in res.hypothesis], bool)
    out.update(
        body_pose=res.body_pose,
        full_pose=res.full_pose,
        joints=res.joints,
        vertices=res.vertices,
        stage_losses=res.stage_losses,
        stage_start=res.stage_start,
        stage_steps=res.stage_steps,
        stage_capped=res.stage_capped,
        terms=res.terms,
        loss=res.loss,
        init_depth=res.init_depth,
        collisions=res.collisions,
        collision_overflow=res.collision_overflow,
        hypothesis=res.hypothesis,
        hypothesis_losses=res.hypothesis_losses,
        hypothesis_prune_losses=res.hypothesis_prune_losses,
        hypothesis_names=[HYPOTHESES[int(h)][0] for h in res.hypothesis],
        flipped=turned,
        valid=valid,
    )
    return out
