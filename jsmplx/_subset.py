"""Evaluate only the vertices an objective reads.

The data term needs the skeleton joints, the 21 vertex joints and the face landmarks: a few
hundred vertices of the 10,475. Rest joints are linear in the blend-shape coefficients, so
``J(β, ψ) = J_reg·T + (J_reg·S)·[β, ψ]`` is precomputed; pose correctives and skinning are then
evaluated for a gathered vertex subset only (rows of ``posedirs``, ``shapedirs`` and
``weights``). The result equals ``forward(...).joints``. The collision stages use the same
machinery for the vertices of the colliding triangles.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from ._forward import (
    SMPLXParams,
    _field,
    dynamic_contour_rows,
    full_pose,
    rigid_transforms,
    skin,
)
from ._model import SMPLXModel
from ._rotations import rodrigues

__all__ = [
    "VertexSubset",
    "gather_vertices",
    "JointsModel",
    "joints_model",
    "PoseState",
    "pose_state",
    "pose_subset",
    "joints_from_state",
    "forward_joints",
]


class VertexSubset(eqx.Module):
    """Rows of the model's per-vertex arrays for ``M`` chosen vertices."""

    v_template: Float[Array, "M 3"]
    shapedirs: Float[Array, "M 3 S"]
    posedirs: Float[Array, "P M3"] | None  # None: correctives already in v_template
    lbs_weights: Float[Array, "M J"]


def gather_vertices(model: SMPLXModel, ids: Int[Array, " M"]) -> VertexSubset:
    """The per-vertex arrays of ``model`` at vertex ``ids`` (traceable: ids may be traced)."""
    cols = (ids[:, None] + model.num_vertices * jnp.arange(3)).reshape(-1)  # coordinate-major
    return VertexSubset(
        v_template=model.v_template[ids],
        shapedirs=model.shapedirs[ids],
        posedirs=jnp.take(model.posedirs_cm, cols, axis=1),
        lbs_weights=model.lbs_weights[ids],
    )


class JointsModel(eqx.Module):
    """The part of an :class:`SMPLXModel` that the output joints depend on."""

    model: SMPLXModel  # hand components, pose mean and static counts are read from it
    j_template: Float[Array, "J 3"]
    j_shapedirs: Float[Array, "J 3 S"]
    vertices: VertexSubset
    vertex_joint_idx: Int[Array, " 21"]
    lmk_corner_idx: Int[Array, "L 3"]
    dynamic_corner_idx: Int[Array, "79 17 3"]


def joints_model(model: SMPLXModel, face: bool = True) -> JointsModel:
    """Build the joint-vertex subset of ``model`` (numpy, outside ``jit``; once per model).

    ``face=False``: the subset holds the 21 vertex joints only (nose, eyes, ears, toes, heels,
    fingertips; REFERENCE §2) and every face landmark reads the first subset vertex instead of
    its own corners. The body, hand and vertex joints are then exact and the landmarks are
    placeholders: for a stage whose face keypoints weigh 0, where the objective, its value and
    its gradient do not depend on them (the data term multiplies them by 0). It saves the posing
    of the landmark corners (55 of the 76 subset vertices of the embedded body)."""
    faces = np.asarray(model.faces)
    need = [np.asarray(model.vertex_joint_ids)]
    lmk = faces[np.asarray(model.lmk_faces_idx)].reshape(-1, 3)
    dyn = faces[np.asarray(model.dynamic_lmk_faces_idx)] if model.use_face_contour else None
    if face:
        need.append(lmk.reshape(-1))
        if dyn is not None:
            need.append(dyn.reshape(-1))
    subset = np.unique(np.concatenate(need))
    lookup = np.zeros(model.num_vertices, np.int32)
    lookup[subset] = np.arange(subset.size, dtype=np.int32)
    # face=False: the landmarks' corners are not in the subset, and lookup sends them to row 0
    # numpy, then one device_put per array: eager JAX ops and jnp.asarray compile a program each
    jr, vt, sd = (np.asarray(a) for a in (model.j_regressor, model.v_template, model.shapedirs))
    pd = np.asarray(model.blend_cm)[model.num_betas + model.num_expression_coeffs :]
    cols = (subset[:, None] + model.num_vertices * np.arange(3)).reshape(-1)  # coordinate-major
    return JointsModel(
        model=model,
        j_template=jax.device_put(jr @ vt),
        j_shapedirs=jax.device_put(np.einsum("jv,vks->jks", jr, sd)),
        vertices=VertexSubset(
            v_template=jax.device_put(vt[subset]),
            shapedirs=jax.device_put(sd[subset]),
            posedirs=jax.device_put(pd[:, cols]),
            lbs_weights=jax.device_put(np.asarray(model.lbs_weights)[subset]),
        ),
        vertex_joint_idx=jax.device_put(lookup[np.asarray(model.vertex_joint_ids)]),
        lmk_corner_idx=jax.device_put(lookup[lmk]),
        dynamic_corner_idx=jax.device_put(
            lookup[dyn] if dyn is not None else np.zeros((79, 17, 3), np.int32)
        ),
    )


class PoseState(eqx.Module):
    """What every vertex of a posed body shares: the pose vector, blend coefficients, pose
    feature, skinning transforms, posed joints and translation."""

    pose: Float[Array, " P3"]
    coeffs: Float[Array, " S"]
    feature: Float[Array, " F"]
    joints: Float[Array, "J 3"]
    transforms: Float[Array, "J 3 4"]
    transl: Float[Array, " 3"]


def pose_feature(rots: Float[Array, "J 3 3"]) -> Float[Array, " F"]:
    """The pose feature of the correctives (step 4): ``R_j − I`` of every joint but the root,
    flattened."""
    return (rots[1:] - jnp.eye(3, dtype=rots.dtype)).reshape(-1)


def pose_state(jm: JointsModel, params: SMPLXParams) -> PoseState:
    """Steps 1 and 3–5 of the forward pass without the mesh: rest joints from the precomputed
    linear map ``J_reg·(T + S·c)``, rotations, pose feature and the kinematic chain."""
    model = jm.model
    dt = model.v_template.dtype
    pose = full_pose(model, params)
    coeffs = [_field(params.betas, model.num_betas, dt, "betas")]
    if model.num_expression_coeffs:
        coeffs.append(_field(params.expression, model.num_expression_coeffs, dt, "expression"))
    c = jnp.concatenate(coeffs)
    rest_joints = jm.j_template + jnp.einsum("jks,s->jk", jm.j_shapedirs, c)
    rots = rodrigues(pose.reshape(-1, 3))
    feature = pose_feature(rots)
    joints, transforms = rigid_transforms(rots, rest_joints, model.parents)
    transl = _field(params.transl, 3, dt, "transl")
    return PoseState(pose, c, feature, joints, transforms, transl)


def pose_subset(state: PoseState, sub: VertexSubset) -> Float[Array, "M 3"]:
    """Steps 2, 4 (correctives), 5 (skinning) and 8 for the subset's vertices only."""
    v_shaped = sub.v_template + jnp.einsum("vks,s->vk", sub.shapedirs, state.coeffs)
    v_posed = v_shaped
    if sub.posedirs is not None:
        v_posed = v_shaped + (state.feature @ sub.posedirs).reshape(-1, 3)
    return skin(sub.lbs_weights, state.transforms, v_posed) + state.transl


def joints_from_state(jm: JointsModel, state: PoseState, verts: Float[Array, "M 3"]) -> Array:
    """Output joints (REFERENCE §2 order) from the pose state and the posed subset vertices."""
    model = jm.model
    out = [state.joints + state.transl, verts[jm.vertex_joint_idx]]
    if model.kind == "smplx":
        out.append(jnp.einsum("lcd,lc->ld", verts[jm.lmk_corner_idx], model.lmk_bary_coords))
        if model.use_face_contour:
            row = dynamic_contour_rows(state.pose)
            corners = verts[jm.dynamic_corner_idx[row]]
            out.append(jnp.einsum("lcd,lc->ld", corners, model.dynamic_lmk_bary_coords[row]))
    return jnp.concatenate(out, axis=0)


def forward_joints(jm: JointsModel, params: SMPLXParams) -> Float[Array, "N 3"]:
    """``forward(model, params).joints`` evaluated on the joint-vertex subset only."""
    state = pose_state(jm, params)
    return joints_from_state(jm, state, pose_subset(state, jm.vertices))
