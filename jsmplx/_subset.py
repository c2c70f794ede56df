"""Evaluate only the vertices the keypoint objective reads.

The data term needs the skeleton joints, the 21 vertex joints and the face landmarks: a few
hundred vertices of the 10,475. Rest joints are linear in the blend-shape coefficients, so
``J(β, ψ) = J_reg·T + (J_reg·S)·[β, ψ]`` is precomputed; pose correctives and skinning are then
evaluated for the gathered vertex subset only (rows of ``posedirs``, ``shapedirs`` and
``weights`` fixed when the subset is built). The result equals ``forward(...).joints``.
"""

from __future__ import annotations

import equinox as eqx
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

__all__ = ["JointsModel", "joints_model", "forward_joints"]


class JointsModel(eqx.Module):
    """The part of an :class:`SMPLXModel` that the output joints depend on (``M`` vertices)."""

    model: SMPLXModel  # the hand components, pose mean and static counts are read from it
    j_template: Float[Array, "J 3"]
    j_shapedirs: Float[Array, "J 3 S"]
    v_template: Float[Array, "M 3"]
    shapedirs: Float[Array, "M 3 S"]
    posedirs: Float[Array, "P M3"]
    lbs_weights: Float[Array, "M J"]
    vertex_joint_idx: Int[Array, " 21"]
    lmk_corner_idx: Int[Array, "L 3"]
    dynamic_corner_idx: Int[Array, "79 17 3"]


def joints_model(model: SMPLXModel) -> JointsModel:
    """Build the vertex subset of ``model`` (numpy, outside ``jit``; once per model)."""
    faces = np.asarray(model.faces)
    need = [np.asarray(model.vertex_joint_ids)]
    lmk = faces[np.asarray(model.lmk_faces_idx)].reshape(-1, 3)
    need.append(lmk.reshape(-1))
    dyn = faces[np.asarray(model.dynamic_lmk_faces_idx)] if model.use_face_contour else None
    if dyn is not None:
        need.append(dyn.reshape(-1))
    subset = np.unique(np.concatenate(need))
    pos = {int(v): k for k, v in enumerate(subset)}
    remap = np.vectorize(lambda v: pos[int(v)], otypes=[np.int32])

    v3 = np.stack([3 * subset, 3 * subset + 1, 3 * subset + 2], axis=1).reshape(-1)
    j_template = model.j_regressor @ model.v_template
    j_shapedirs = jnp.einsum("jv,vks->jks", model.j_regressor, model.shapedirs)
    return JointsModel(
        model=model,
        j_template=j_template,
        j_shapedirs=j_shapedirs,
        v_template=model.v_template[subset],
        shapedirs=model.shapedirs[subset],
        posedirs=model.posedirs[:, v3],
        lbs_weights=model.lbs_weights[subset],
        vertex_joint_idx=jnp.asarray(remap(np.asarray(model.vertex_joint_ids))),
        lmk_corner_idx=jnp.asarray(remap(lmk) if lmk.size else np.zeros((0, 3), np.int32)),
        dynamic_corner_idx=jnp.asarray(
            remap(dyn) if dyn is not None else np.zeros((79, 17, 3), np.int32)
        ),
    )


def forward_joints(jm: JointsModel, params: SMPLXParams) -> Float[Array, "N 3"]:
    """``forward(model, params).joints`` evaluated on the vertex subset only.

    Same steps as :func:`jsmplx.forward` (REFERENCE §3), with the rest joints taken from the
    precomputed linear map and the correctives and skinning restricted to the subset.
    """
    model = jm.model
    dt = model.v_template.dtype
    pose = full_pose(model, params)
    coeffs = [_field(params.betas, model.num_betas, dt, "betas")]
    if model.num_expression_coeffs:
        coeffs.append(_field(params.expression, model.num_expression_coeffs, dt, "expression"))
    c = jnp.concatenate(coeffs)
    rest_joints = jm.j_template + jnp.einsum("jks,s->jk", jm.j_shapedirs, c)
    v_shaped = jm.v_template + jnp.einsum("vks,s->vk", jm.shapedirs, c)
    rots = rodrigues(pose.reshape(-1, 3))
    feat = (rots[1:] - jnp.eye(3, dtype=dt)).reshape(-1)
    v_posed = v_shaped + (feat @ jm.posedirs).reshape(-1, 3)
    joints, transforms = rigid_transforms(rots, rest_joints, model.parents)
    verts = skin(jm.lbs_weights, transforms, v_posed)
    out = [joints, verts[jm.vertex_joint_idx]]
    if model.kind == "smplx":
        out.append(jnp.einsum("lcd,lc->ld", verts[jm.lmk_corner_idx], model.lmk_bary_coords))
        if model.use_face_contour:
            row = dynamic_contour_rows(pose)
            out.append(
                jnp.einsum(
                    "lcd,lc->ld", verts[jm.dynamic_corner_idx[row]], model.dynamic_lmk_bary_coords[row]
                )
            )
    t = _field(params.transl, 3, dt, "transl")
    return jnp.concatenate(out, axis=0) + t
