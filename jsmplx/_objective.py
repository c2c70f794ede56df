"""The SMPLify-X objective of one annealing stage, as a pure function of the fit variables.

``E = E_J + λ_θ² E_θ + λ_α E_α + λ_h² E_h + λ_ψ² E_ψ + λ_β² E_β + E_jaw + λ_C E_C``
(SMPLify-X Eq. (1) and supplementary §3; REFERENCE §6): the robust, confidence-weighted
reprojection term, the body-pose prior (VPoser latent, GMM or L2), the bending prior on elbows
and knees, L2 priors on hand PCA, expression and shape, the per-axis jaw prior and the
self-collision penalty. Every weight of a stage is a leaf of :class:`StageWeights`, so a sweep
over weights is a ``vmap``.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Mapping
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from . import openpose, priors
from . import vposer as _vposer
from ._camera import CAMERA_INIT_TARGETS, project
from ._forward import SMPLXParams, forward
from ._model import SMPLXModel
from ._rotations import rodrigues
from ._subset import (
    JointsModel,
    VertexSubset,
    gather_vertices,
    joints_from_state,
    joints_model,
    pose_state,
    pose_subset,
)
from .collision import penetration_penalty as _penalty

__all__ = [
    "StageWeights",
    "default_schedule",
    "schedule_from_config",
    "stage",
    "FitVariables",
    "FrameData",
    "BodyPrior",
    "FitProblem",
    "make_problem",
    "gmof",
    "body_params",
    "data_term",
    "objective",
    "camera_objective",
    "PairMesh",
    "pair_mesh",
    "SurfaceTargets",
    "with_surface_targets",
    "model_points",
    "mesh_points",
    "without_face",
    "with_decoder_weights",
]

# The published 5-stage schedule (REFERENCE §6).
_SCHEDULE = dict(
    data=(1.0, 1.0, 1.0, 1.0, 1.0),
    body=(404.0, 404.0, 57.4, 4.78, 4.78),
    shape=(100.0, 50.0, 10.0, 5.0, 5.0),
    expression=(100.0, 50.0, 10.0, 5.0, 5.0),
    hand=(404.0, 404.0, 57.4, 4.78, 4.78),
    jaw=((4040.0, 40400.0, 40400.0), (4040.0, 40400.0, 40400.0), (574.0, 5740.0, 5740.0),
         (47.8, 478.0, 478.0), (47.8, 478.0, 478.0)),
    hand_joints=(0.0, 0.0, 0.0, 0.1, 2.0),
    face_joints=(0.0, 0.0, 0.0, 0.0, 2.0),
    collision=(0.0, 0.0, 0.0, 0.01, 1.0),
)  # fmt: skip


class StageWeights(eqx.Module):
    """The λ of one stage (scalars) or of a schedule (a leading stage axis on every leaf).

    ``data`` multiplies the data weight ``1000 / H``; ``body``, ``shape``, ``expression`` and
    ``hand`` enter their L2 priors squared; ``jaw`` (3 per-axis weights) enters inside the
    square; ``hand_joints`` / ``face_joints`` scale the reprojection weights of hand and face
    keypoints; ``collision`` is linear. The bending prior's weight is ``3.17 · body``.
    """

    data: Float[Array, "*S"]
    body: Float[Array, "*S"]
    shape: Float[Array, "*S"]
    expression: Float[Array, "*S"]
    hand: Float[Array, "*S"]
    jaw: Float[Array, "*S 3"]
    hand_joints: Float[Array, "*S"]
    face_joints: Float[Array, "*S"]
    collision: Float[Array, "*S"]


def default_schedule(dtype: Any = jnp.float32) -> StageWeights:
    """The five stages of SMPLify-X (REFERENCE §6), stacked along a leading axis."""
    return _stacked(_SCHEDULE, dtype)


def _stacked(values: dict[str, Any], dtype: Any) -> StageWeights:
    """A :class:`StageWeights` of float lists, cast on the host and transferred once each."""
    dt = jax.dtypes.canonicalize_dtype(dtype)
    return StageWeights(**{k: jax.device_put(np.asarray(v, dt)) for k, v in values.items()})


_CONFIG_KEYS = dict(
    data="data_weights",
    body="body_pose_prior_weights",
    shape="shape_weights",
    expression="expr_weights",
    hand="hand_pose_prior_weights",
    jaw="jaw_pose_prior_weights",
    hand_joints="hand_joints_weights",
    face_joints="face_joints_weights",
    collision="coll_loss_weights",
)


def schedule_from_config(config: Any, dtype: Any = jnp.float32) -> StageWeights:
    """Stage weights from a :class:`jsmplx.FitConfig` or a mapping with the reference's YAML
    keys (``body_pose_prior_weights``, ``shape_weights``, …, ``coll_loss_weights``)."""
    get = config.get if isinstance(config, Mapping) else lambda k: getattr(config, k)
    values = {}
    for field, key in _CONFIG_KEYS.items():
        v = get(key)
        if v is None:
            v = _SCHEDULE[field]
        values[field] = np.asarray(v, dtype=np.float64)
    n = {len(v) for v in values.values()}
    if len(n) != 1:
        raise ValueError(f"stage weight lists have different lengths: {sorted(n)}")
    return _stacked(values, dtype)


def stage(schedule: StageWeights, i: int) -> StageWeights:
    """Weights of stage ``i`` of a stacked schedule."""
    return jax.tree_util.tree_map(lambda x: x[i], schedule)


class FitVariables(eqx.Module):
    """What a stage optimises: camera translation, global orientation, body pose (VPoser latent
    or 63 axis-angle numbers), shape, expression, jaw, eyes and hand-pose PCA coefficients."""

    transl: Float[Array, " 3"]
    global_orient: Float[Array, " 3"]
    body: Float[Array, " D"]
    betas: Float[Array, " B"]
    expression: Float[Array, " E"]
    jaw_pose: Float[Array, " 3"]
    leye_pose: Float[Array, " 3"]
    reye_pose: Float[Array, " 3"]
    left_hand_pose: Float[Array, " H"]
    right_hand_pose: Float[Array, " H"]


class FrameData(eqx.Module):
    """Observations of one person: targets (``T`` = 118 / 135 pixel positions), confidences,
    camera intrinsics, image height (for the data weight ``1000 / H``) and the depth guess."""

    keypoints: Float[Array, "T 2"]
    confidence: Float[Array, " T"]
    focal_length: Float[Array, ""]
    center: Float[Array, " 2"]
    image_height: Float[Array, ""]
    init_depth: Float[Array, ""]


class BodyPrior(eqx.Module):
    """The body-pose prior: ``kind`` is ``"vposer"`` (latent ``z``), ``"gmm"`` or ``"l2"``
    (both on the 63-D axis-angle body pose). ``decoder``: the VPoser decoder's weights in
    ``(in, out)`` layout (:func:`with_decoder_weights`, which the fit programs call once
    before their loops), or ``None``; the objective is the same either way."""

    kind: str = eqx.field(static=True)
    vposer: _vposer.VPoserParams | None = None
    gmm: priors.GMMPrior | None = None
    decoder: _vposer.DecoderWeights | None = None

    @property
    def dim(self) -> int:
        return int(self.vposer.dec_fc1.weight.shape[-1]) if self.kind == "vposer" else 63


class SurfaceTargets(eqx.Module):
    """Targets fitted to points of the body's surface rather than to joints (a detector's
    surface keypoint, e.g. a COCO hip): ``S`` points, each the barycentric combination
    ``Σ_c b_sc · v(i_sc)`` of three posed vertices (one vertex: ids ``(i, i, i)``, weights
    ``(1, 0, 0)``; a vertex pair's midpoint: ``(i, j, j)``, ``(½, ½, 0)``), the same
    construction as the model's face landmarks (REFERENCE §3 step 6). Only the ``M`` distinct
    vertices are gathered and posed (:func:`jsmplx._subset.pose_subset`); ``corners`` index
    them, ``vertex_ids`` are their ids in the full mesh."""

    vertices: VertexSubset
    vertex_ids: Int[Array, " M"]
    corners: Int[Array, "S 3"]
    bary: Float[Array, "S 3"]


class FitProblem(eqx.Module):
    """Everything constant across the frames of a fit: the model (full and joints-only), the
    body prior, the target→joint map, the base joint weights and the collision set-up.

    ``joint_map`` indexes :func:`model_points`: the model's output joints, then the points of
    ``surface`` (:func:`with_surface_targets`; ``None``: every target is a joint).
    ``joints_no_face``: the joints-only model without the face landmarks
    (:func:`jsmplx._subset.joints_model` with ``face=False``), which the fit uses in the
    stages whose face keypoints weigh 0 (:func:`without_face`; ``None``: not used)."""

    model: SMPLXModel
    joints: JointsModel
    prior: BodyPrior
    joint_map: Int[Array, " T"]
    base_weights: Float[Array, " T"]
    is_hand: Bool[Array, " T"]
    is_face: Bool[Array, " T"]
    rho: float = eqx.field(static=True, default=100.0)
    depth_weight: float = eqx.field(static=True, default=100.0)
    collision: Any = None  # a jsmplx.collision.SelfCollision (or None)
    surface: SurfaceTargets | None = None
    joints_no_face: JointsModel | None = None


def without_face(problem: FitProblem) -> FitProblem:
    """``problem`` with its face-free joints model (``joints_no_face``) in place of ``joints``:
    the same objective, value and gradient in every stage whose ``face_joints`` weight is 0
    (the face landmarks are placeholders there, multiplied by 0), at a lower cost. ``problem``
    itself where it has none."""
    if problem.joints_no_face is None:
        return problem
    return eqx.tree_at(lambda p: p.joints, problem, problem.joints_no_face)


def with_decoder_weights(problem: FitProblem) -> FitProblem:
    """``problem`` with its VPoser decoder's weights also in ``(in, out)`` layout
    (:func:`jsmplx.vposer.decoder_weights`), which :func:`objective` then decodes with: the same
    values and derivatives, fewer strided reads per evaluation. Traceable; call it once per
    compiled fit, outside the solver's loops. ``problem`` itself without a VPoser prior or when
    the weights are already there."""
    prior = problem.prior
    if prior.kind != "vposer" or prior.decoder is not None:
        return problem
    weights = _vposer.decoder_weights(prior.vposer)
    return eqx.tree_at(lambda p: p.prior.decoder, problem, weights, is_leaf=lambda x: x is None)


def make_problem(
    model: SMPLXModel,
    prior: BodyPrior,
    *,
    rho: float = 100.0,
    depth_weight: float = 100.0,
    ignore_targets: tuple[int, ...] = (1, 9, 12),
    use_hands: bool = True,
    use_face: bool = True,
    collision: Any = None,
) -> FitProblem:
    """Assemble a :class:`FitProblem` (numpy, outside ``jit``): the OpenPose map of the model's
    layout, zero base weight for Neck / hips (``ignore_targets``) and unmatched targets."""
    jmap = openpose.model_joint_map(model.kind, model.use_face_contour)
    n = jmap.shape[0]
    base = np.ones(n)
    base[list(ignore_targets)] = 0.0
    base[jmap < 0] = 0.0
    sl = openpose.target_slices(model.use_face_contour)
    is_hand = np.zeros(n, bool)
    is_hand[sl["left_hand"]] = is_hand[sl["right_hand"]] = True
    is_face = np.zeros(n, bool)
    is_face[sl["face"]] = True
    if "contour" in sl:
        is_face[sl["contour"]] = True
    if not use_hands:
        base[is_hand] = 0.0
    if not use_face:
        base[is_face] = 0.0
    dt = model.v_template.dtype
    return FitProblem(
        model=model,
        joints=joints_model(model),
        joints_no_face=joints_model(model, face=False) if model.kind == "smplx" else None,
        prior=prior,
        # cast on the host, then one transfer each (a cast on the device is a compiled program)
        joint_map=jax.device_put(np.maximum(jmap, 0).astype(np.int32)),
        base_weights=jax.device_put(base.astype(np.dtype(dt))),
        is_hand=jax.device_put(is_hand),
        is_face=jax.device_put(is_face),
        rho=float(rho),
        depth_weight=float(depth_weight),
        collision=collision,
    )


def gmof(residual: Float[Array, "*shape"], rho: float) -> Float[Array, "*shape"]:
    """Geman–McClure robustifier ``ρ² r² / (r² + ρ²)`` (SMPLify-X data term, ρ = 100 px)."""
    r2 = residual * residual
    return rho**2 * r2 / (r2 + rho**2)


def body_pose_of(problem: FitProblem, body: Float[Array, " D"]) -> Float[Array, " 63"]:
    """The 63-D axis-angle body pose: VPoser-decoded latent, or the variable itself."""
    if problem.prior.kind == "vposer":
        aa, _ = _vposer.decode(problem.prior.vposer, body, problem.prior.decoder)
        return aa.reshape(63)
    return body


def body_params(problem: FitProblem, v: FitVariables) -> tuple[SMPLXParams, Array]:
    """Model parameters of the fit variables (``transl`` = camera translation, R = I)."""
    pose63 = body_pose_of(problem, v.body)
    model = problem.model
    pose = pose63 if model.kind != "smpl" else jnp.concatenate([pose63, jnp.zeros(6, pose63.dtype)])
    smplx = model.kind == "smplx"
    hands = model.kind != "smpl"
    p = SMPLXParams(
        betas=v.betas,
        expression=v.expression if smplx else None,
        global_orient=v.global_orient,
        body_pose=pose,
        left_hand_pose=v.left_hand_pose if hands else None,
        right_hand_pose=v.right_hand_pose if hands else None,
        jaw_pose=v.jaw_pose if smplx else None,
        leye_pose=v.leye_pose if smplx else None,
        reye_pose=v.reye_pose if smplx else None,
        transl=v.transl,
    )
    return p, pose63


def data_term(
    problem: FitProblem,
    joints: Float[Array, "N 3"],
    data: FrameData,
    w: StageWeights,
) -> Float[Array, ""]:
    """Reprojection term ``(data_w)² Σ_i (w_i c_i)² Σ_{x,y} GMoF(Π(J_i) − x_i)`` with
    ``data_w = λ_data · 1000 / H`` and per-target weights: 1 for body keypoints (0 for Neck,
    hips), ``hand_joints`` for hands, ``face_joints`` for the face. ``joints``: the points of
    :func:`model_points` (output joints, then the problem's surface points)."""
    need = problem.model.num_output_joints
    if problem.surface is not None:
        need += problem.surface.corners.shape[0]
    if joints.shape[0] != need:
        raise ValueError(f"data_term needs the {need} points of model_points (output joints "
                         f"and surface targets), got {joints.shape[0]}")  # fmt: skip
    zero = jnp.zeros(3, joints.dtype)
    proj = project(joints[problem.joint_map], data.focal_length, data.center, zero)
    jw = problem.base_weights * jnp.where(
        problem.is_hand, w.hand_joints, jnp.where(problem.is_face, w.face_joints, 1.0)
    )
    wc = jw * data.confidence
    robust = gmof(data.keypoints - proj, problem.rho)
    dw = w.data * 1000.0 / data.image_height
    return dw**2 * jnp.sum(wc[:, None] ** 2 * robust)


def prior_terms(
    problem: FitProblem, v: FitVariables, pose63: Array, w: StageWeights
) -> dict[str, Array]:
    """The prior terms of the stage objective (REFERENCE §6), each already weighted."""
    kind = problem.prior.kind
    if kind == "vposer":
        body = priors.vposer_latent_prior(v.body, w.body)
    elif kind == "gmm":
        body = priors.gmm_prior(problem.prior.gmm, pose63, w.body)
    else:
        body = priors.l2_prior(pose63, w.body)
    return {
        "body_pose": body,
        "angle": priors.angle_prior(pose63, priors.ANGLE_PRIOR_SCALE * w.body),
        "shape": priors.l2_prior(v.betas, w.shape),
        "expression": priors.l2_prior(v.expression, w.expression),
        "hands": priors.l2_prior(v.left_hand_pose, w.hand)
        + priors.l2_prior(v.right_hand_pose, w.hand),
        "jaw": priors.jaw_prior(v.jaw_pose, w.jaw),
    }


class PairMesh(eqx.Module):
    """The vertices of the colliding triangles only: a gathered :class:`VertexSubset` of at most
    ``M`` vertices, the corners of each pair's two triangles as local indices, and the pairs
    as indices into those ``2K`` triangles (-1 for padding or dropped pairs)."""

    vertices: VertexSubset
    triangles: Int[Array, "K2 3"]
    pairs: Int[Array, "K 2"]
    overflow: Array
    skip_empty: bool = eqx.field(static=True, default=False)


def pair_mesh(
    model: SMPLXModel,
    pairs: Int[Array, "K 2"],
    max_vertices: int,
    feature: Float[Array, " P"] | None = None,
    skip_empty: bool = False,
) -> PairMesh:
    """Gather the per-vertex arrays of the corners of the face ``pairs`` (traceable).

    The distinct corner vertices are found by a sort (ranks of first occurrences); pairs whose
    corners do not fit in ``max_vertices`` are dropped and ``overflow`` is set. ``feature``:
    the pose feature ``f(θ₀)`` (REFERENCE §3 step 4) of the pose to freeze the correctives
    at: the subset's template then carries ``P·f(θ₀)`` and has no ``posedirs``, so posing it
    at any θ skins ``T + B_S(β) + P·f(θ₀)`` (``FitOptions.frozen_correctives``; no gradient
    flows to ``feature``). ``None``: the correctives of the pose it is posed at.
    ``skip_empty``: :func:`objective` evaluates the pair mesh's posing and penalty through
    :func:`when_any` (the same value and gradient, skipped when no pair of the batch's rows is
    live) instead of masking every slot.
    """
    k = pairs.shape[0]
    live = jnp.all(pairs >= 0, -1)
    corners = model.faces[jnp.where(live[:, None], pairs, 0)]  # (K, 2, 3)
    ids = jnp.where(live[:, None, None], corners, -1).reshape(-1)
    order = jnp.argsort(ids)
    srt = ids[order]
    first = jnp.concatenate([jnp.ones((1,), bool), srt[1:] != srt[:-1]])
    rank = jnp.cumsum(first) - 1
    inv = jnp.zeros_like(ids).at[order].set(rank.astype(ids.dtype)).reshape(k, 2, 3)
    uniq = jnp.zeros((max_vertices,), ids.dtype).at[jnp.where(first, rank, max_vertices)].set(
        srt, mode="drop"
    )
    fits = jnp.all(inv < max_vertices, axis=(1, 2))
    ok = live & fits
    local = jnp.minimum(inv, max_vertices - 1)
    tri = jnp.concatenate([local[:, 0], local[:, 1]], axis=0)
    ar = jnp.arange(k, dtype=pairs.dtype)
    lp = jnp.where(ok[:, None], jnp.stack([ar, ar + k], -1), -1)
    sub = gather_vertices(model, jnp.maximum(uniq, 0))
    if feature is not None:
        corr = (jax.lax.stop_gradient(feature) @ sub.posedirs).reshape(-1, 3)
        sub = VertexSubset(sub.v_template + corr, sub.shapedirs, None, sub.lbs_weights)
    return PairMesh(
        vertices=sub,
        triangles=tri,
        pairs=lp,
        overflow=jnp.any(live & ~fits),
        skip_empty=skip_empty,
    )


def _value_and_grad_if(fn: Callable[[Any, Any], Array], live: Array, x: Any, consts: Any,
                       gradient: bool) -> tuple[Array, Any]:  # fmt: skip
    """``fn(x, consts)`` and (``gradient``) its gradient in ``x``, in a ``while_loop`` of at
    most one step that runs only when ``live``: zeros otherwise. Under ``vmap`` the step runs
    when ``live`` holds for some row, else not at all. ``x`` rides in the loop's carry and the
    step replaces it by zeros: were it a constant of the loop, or passed on unchanged, the
    whole step would be loop-invariant, and XLA hoists invariant code out of a loop (it would
    then run even when the loop does not)."""
    zeros = jax.tree_util.tree_map(jnp.zeros_like, x)
    dtype = jax.tree_util.tree_leaves(x)[0].dtype

    def step(c: tuple) -> tuple:
        xc = c[3]
        if gradient:
            value, grad = jax.value_and_grad(fn)(xc, consts)
        else:
            value, grad = fn(xc, consts), c[2]
        return jnp.ones((), bool), value.astype(dtype), grad, zeros

    init = (~live, jnp.zeros((), dtype), zeros, x)
    _, value, grad, _ = jax.lax.while_loop(lambda c: ~c[0], step, init)
    return value, grad


@functools.partial(jax.custom_jvp, nondiff_argnums=(0,))
def _when_any(fn: Callable[[Any, Any], Array], live: Array, x: Any, consts: Any) -> Array:
    return _value_and_grad_if(fn, live, x, consts, False)[0]


@_when_any.defjvp
def _when_any_jvp(fn: Callable[[Any, Any], Array], primals: tuple,
                  tangents: tuple) -> tuple[Array, Array]:  # fmt: skip
    live, x, consts = primals
    value, grad = _value_and_grad_if(fn, live, x, consts, True)
    dots = jax.tree_util.tree_map(lambda g, t: jnp.sum(g * t), grad, tangents[1])
    return value, sum(jax.tree_util.tree_leaves(dots))


def when_any(live: Array, fn: Callable[[Any, Any], Array], x: Any, consts: Any = None) -> Array:
    """``fn(x, consts)`` (a scalar that is 0 unless ``live``) computed only when ``live``: the
    same value and first derivatives in ``x``, 0 at no cost when not ``live``, and under
    ``vmap`` skipped when ``live`` holds for no row. ``consts`` (arrays the value depends on
    but that are not differentiated: their tangents are ignored) and ``live`` are arguments,
    not closed over, so that the function can be traced inside other transformations. The
    collision stages use it for the penalty of a detection block (:attr:`PairMesh.skip_empty`):
    ``live`` when a pair is. Differentiable once in forward and reverse mode (the gradient is
    formed with the value; no second derivative)."""
    return _when_any(fn, live, x, consts)


def _pair_penalty(state: Any, pm: PairMesh, sigma: float, penalize_outside: bool) -> Array:
    """E_C (eq. (1)) of the pair mesh ``pm`` posed by ``state``."""
    tris = pose_subset(state, pm.vertices)[pm.triangles]
    return _penalty(tris, pm.pairs, sigma, penalize_outside)


def objective(
    v: FitVariables,
    data: FrameData,
    w: StageWeights,
    problem: FitProblem,
    with_collision: bool = False,
    pairs: PairMesh | None = None,
) -> tuple[Float[Array, ""], dict[str, Array]]:
    """Stage objective (SMPLify-X Eq. (1)) and its weighted terms as aux.

    The joints come from the vertex-subset path of :mod:`jsmplx._subset`. With collision,
    ``λ_C · E_C`` is added: on the triangles of a :class:`PairMesh` (only their vertices are
    posed) when ``pairs`` is given, else on the full posed mesh with pairs detected here
    (without gradient). Static: ``with_collision`` and everything static in ``problem``.
    """
    params, pose63 = body_params(problem, v)
    terms = prior_terms(problem, v, pose63, w)
    state = pose_state(problem.joints, params)
    joints = joints_from_state(problem.joints, state, pose_subset(state, problem.joints.vertices))
    joints = _with_surface(problem, state, joints)
    terms["collision"] = jnp.zeros((), joints.dtype)
    if with_collision and problem.collision is not None:
        coll = problem.collision
        if pairs is None:
            e_c = coll.penalty(forward(problem.model, params).vertices)
        else:
            pen = functools.partial(_pair_penalty, sigma=coll.sigma,
                                    penalize_outside=coll.penalize_outside)  # fmt: skip
            if pairs.skip_empty:
                e_c = when_any(jnp.any(pairs.pairs[:, 0] >= 0), pen, state, pairs)
            else:
                e_c = pen(state, pairs)
        terms["collision"] = w.collision * e_c
    terms["data"] = data_term(problem, joints, data, w)
    total = sum(terms.values())
    return total, terms


def camera_objective(
    v: FitVariables,
    data: FrameData,
    w: StageWeights,
    problem: FitProblem,
    rest_joints: Float[Array, "J 3"] | None = None,
) -> tuple[Float[Array, ""], dict[str, Array]]:
    """Camera stage: squared reprojection error of RHip, LHip, RShoulder, LShoulder times
    ``(1000 / H)²`` plus ``depth_weight² (t_z − t_z,init)²`` (SMPLify-X camera initialisation).
    Undetected targets (confidence 0) are left out.

    ``rest_joints``: optional :func:`model_points` of ``v`` with zero global orientation and
    translation (the camera stage keeps the body fixed, so they can be computed once). The
    joints are then ``R(θ₀)(J − J₀) + J₀ + t`` with ``J₀`` the root joint: in LBS the root
    rotation acts rigidly about the root joint (on joints and, the skinning weights summing to
    one, on vertices), so this equals the full forward pass exactly and costs a 3×3 product
    instead of a body."""
    idx = np.asarray(CAMERA_INIT_TARGETS)
    jm = problem.joint_map[idx]
    if rest_joints is None:
        params, _ = body_params(problem, v)
        joints = model_points(problem, params)[jm]
    else:
        root = rest_joints[0]
        rot = rodrigues(v.global_orient)
        joints = (rest_joints[jm] - root) @ rot.T + root + v.transl
    proj = project(joints, data.focal_length, data.center, jnp.zeros(3, joints.dtype))
    seen = (data.confidence[idx] > 0).astype(joints.dtype)
    dw = 1000.0 / data.image_height
    reproj = dw**2 * jnp.sum(seen[:, None] * (data.keypoints[idx] - proj) ** 2)
    depth = problem.depth_weight**2 * (v.transl[2] - data.init_depth) ** 2
    return reproj + depth, {"data": reproj, "depth": depth}


def with_surface_targets(
    problem: FitProblem,
    rows: tuple[int, ...],
    vertex_ids: Int[np.ndarray, "S 3"],
    bary: Float[np.ndarray, "S 3"],
    weights: tuple[float, ...] | None = None,
) -> FitProblem:
    """``problem`` with target ``rows[s]`` fitted to surface point ``s`` (numpy, outside
    ``jit``): the barycentric combination ``bary[s]`` of the posed vertices ``vertex_ids[s]``
    (:class:`SurfaceTargets`). The data term then projects that point instead of a joint (the
    same robust GMoF term, REFERENCE §6); the row's base weight becomes ``weights[s]``
    (default 1, also where ``ignore_targets`` had zeroed it: the row now means a surface
    point, not the joint whose definition differed)."""
    ids = np.asarray(vertex_ids, np.int64).reshape(len(rows), 3)
    b = np.asarray(bary, np.float64).reshape(len(rows), 3)
    if ids.min(initial=0) < 0 or ids.max(initial=0) >= problem.model.num_vertices:
        raise ValueError(
            f"surface target vertex ids out of range 0..{problem.model.num_vertices - 1}"
        )
    if not np.allclose(b.sum(-1), 1.0):
        raise ValueError("surface target barycentric weights must sum to 1 per point")
    uniq, local = np.unique(ids, return_inverse=True)
    model = problem.model
    dt = model.v_template.dtype
    surface = SurfaceTargets(
        vertices=gather_vertices(model, jnp.asarray(uniq, jnp.int32)),
        vertex_ids=jnp.asarray(uniq, jnp.int32),
        corners=jnp.asarray(local.reshape(ids.shape), jnp.int32),
        bary=jnp.asarray(b, dt),
    )
    jmap = np.array(problem.joint_map)
    base = np.array(problem.base_weights)
    w = np.ones(len(rows)) if weights is None else np.asarray(weights, np.float64)
    for s, r in enumerate(rows):
        jmap[r] = model.num_output_joints + s
        base[r] = w[s]
    return eqx.tree_at(
        lambda p: (p.joint_map, p.base_weights, p.surface),
        problem,
        (jnp.asarray(jmap, jnp.int32), jnp.asarray(base, dt), surface),
        is_leaf=lambda x: x is None,
    )


def _with_surface(problem: FitProblem, state: Any, joints: Array) -> Array:
    """The output ``joints``, then the problem's surface points posed by ``state``."""
    sf = problem.surface
    if sf is None:
        return joints
    verts = pose_subset(state, sf.vertices)
    pts = jnp.einsum("scd,sc->sd", verts[sf.corners], sf.bary)
    return jnp.concatenate([joints, pts], axis=0)


def model_points(problem: FitProblem, params: SMPLXParams) -> Float[Array, "N 3"]:
    """The points ``problem.joint_map`` indexes: ``forward(...).joints`` (REFERENCE §2 order),
    then the surface points of ``problem.surface`` (barycentric combinations of posed
    vertices), evaluated on the gathered vertex subsets only."""
    state = pose_state(problem.joints, params)
    joints = joints_from_state(problem.joints, state, pose_subset(state, problem.joints.vertices))
    return _with_surface(problem, state, joints)


def mesh_points(
    problem: FitProblem, joints: Float[Array, "*B J 3"], vertices: Float[Array, "*B V 3"]
) -> Float[Array, "*B N 3"]:
    """:func:`model_points` from a full forward pass (output ``joints`` and posed ``vertices``,
    numpy or jax, any leading axes): the points every target is fitted to are then
    ``mesh_points(...)[..., joint_map, :]``."""
    sf = problem.surface
    if sf is None:
        return joints
    xp = np if isinstance(vertices, np.ndarray) else jnp
    ids = np.asarray(sf.vertex_ids)[np.asarray(sf.corners)]
    pts = xp.einsum("...scd,sc->...sd", vertices[..., ids, :], xp.asarray(np.asarray(sf.bary)))
    return xp.concatenate([joints, pts.astype(joints.dtype)], axis=-2)
