"""The SMPL-X forward pass (linear blend skinning) as a pure function.

``forward(model, params)`` follows REFERENCE §3 step by step: hand PCA and mean pose, shape
and expression blend shapes, joint regression, Rodrigues rotations and pose correctives, the
rigid kinematic chain, skinning, vertex joints, static and dynamic face landmarks, and the
translation. It is unbatched; batch with ``jax.vmap(forward, in_axes=(None, 0))``.

Layout (chosen for XLA:CPU by profiling forward + gradient at B = 64 on an official-size
model; benchmarks/forward.py times it): vertices are kept coordinate-major, three rows of
``V``, so that the shape and pose blend is one ``(S + P) × 3V`` product, the skinning is one
``(12, J) × (J, V)`` product per body followed by an elementwise loop over whole rows, and the
rest joints come from the precomputed ``J_reg·T`` and ``J_reg·S`` (no product over the
vertices). The blend product is a small primitive (``_blend_p``) whose transpose rule keeps
the large operand in front; it has jvp, transpose and batching rules, so ``forward`` works
under ``jit``, ``vmap``, ``grad``, ``jvp`` / ``jacfwd`` and their compositions.
"""

from __future__ import annotations

import functools
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.core import ShapedArray
from jax.extend.core import Primitive
from jax.interpreters import ad, batching, mlir
from jaxtyping import Array, Float, Int

from ._model import SMPLXModel
from ._rotations import rodrigues

__all__ = [
    "SMPLXParams",
    "SMPLXOutput",
    "forward",
    "full_pose",
    "shaped_rest",
    "rigid_transforms",
    "skin",
    "landmarks",
    "dynamic_contour_rows",
    "zero_params",
]


class SMPLXParams(eqx.Module):
    """Parameters of one body. Any field left ``None`` means zeros.

    ``body_pose`` is 63 axis-angle numbers (69 for SMPL); hand poses are PCA coefficients when
    the model uses PCA, else 45 axis-angle numbers; ``transl`` is added last.
    """

    betas: Float[Array, " B"] | None = None
    expression: Float[Array, " E"] | None = None
    global_orient: Float[Array, " 3"] | None = None
    body_pose: Float[Array, " P"] | None = None
    left_hand_pose: Float[Array, " H"] | None = None
    right_hand_pose: Float[Array, " H"] | None = None
    jaw_pose: Float[Array, " 3"] | None = None
    leye_pose: Float[Array, " 3"] | None = None
    reye_pose: Float[Array, " 3"] | None = None
    transl: Float[Array, " 3"] | None = None


class SMPLXOutput(eqx.Module):
    """Result of :func:`forward`: posed ``vertices``, output ``joints`` (model joints, 21
    vertex joints, landmarks; REFERENCE §2 order) and the ``full_pose`` (mean pose included)."""

    vertices: Float[Array, "V 3"]
    joints: Float[Array, "N 3"]
    full_pose: Float[Array, " P3"]


def _field(x: Array | None, n: int, dtype: jnp.dtype, name: str) -> Array:
    if x is None:
        return jnp.zeros((n,), dtype)
    x = jnp.asarray(x, dtype).reshape(-1)
    if x.shape[0] != n:
        raise ValueError(f"SMPLXParams.{name} has {x.shape[0]} values, expected {n}")
    return x


def zero_params(model: SMPLXModel) -> SMPLXParams:
    """Explicit all-zero parameters of the right lengths for ``model``."""
    dt = model.v_template.dtype
    z = functools.partial(jnp.zeros, dtype=dt)
    hands = model.hand_dim
    smplx = model.kind == "smplx"
    return SMPLXParams(
        betas=z((model.num_betas,)),
        expression=z((model.num_expression_coeffs,)) if smplx else None,
        global_orient=z((3,)),
        body_pose=z((3 * model.num_body_joints,)),
        left_hand_pose=z((hands,)) if hands else None,
        right_hand_pose=z((hands,)) if hands else None,
        jaw_pose=z((3,)) if smplx else None,
        leye_pose=z((3,)) if smplx else None,
        reye_pose=z((3,)) if smplx else None,
        transl=z((3,)),
    )


def full_pose(model: SMPLXModel, params: SMPLXParams) -> Float[Array, " P3"]:
    """Step 1: the full axis-angle pose vector, hand PCA expanded and the mean pose added.

    Order: global_orient, body_pose, (jaw, leye, reye for SMPL-X), left hand, right hand.
    """
    dt = model.v_template.dtype
    parts = [
        _field(params.global_orient, 3, dt, "global_orient"),
        _field(params.body_pose, 3 * model.num_body_joints, dt, "body_pose"),
    ]
    if model.kind == "smplx":
        parts += [
            _field(params.jaw_pose, 3, dt, "jaw_pose"),
            _field(params.leye_pose, 3, dt, "leye_pose"),
            _field(params.reye_pose, 3, dt, "reye_pose"),
        ]
    if model.kind != "smpl":
        for name, comps in (
            ("left_hand_pose", model.left_hand_components),
            ("right_hand_pose", model.right_hand_components),
        ):
            h = _field(getattr(params, name), model.hand_dim, dt, name)
            parts.append(h @ comps if model.use_pca else h)
    return jnp.concatenate(parts) + model.pose_mean


def _blend_coeffs(model: SMPLXModel, params: SMPLXParams) -> Float[Array, " S"]:
    dt = model.v_template.dtype
    coeffs = [_field(params.betas, model.num_betas, dt, "betas")]
    if model.num_expression_coeffs:
        coeffs.append(_field(params.expression, model.num_expression_coeffs, dt, "expression"))
    return jnp.concatenate(coeffs)


def _rest_joints(model: SMPLXModel, c: Float[Array, " S"]) -> Float[Array, "J 3"]:
    """Step 3 without the mesh: ``J_reg·(T + S·c) = J_reg·T + (J_reg·S)·c`` (both precomputed)."""
    return model.j_template + jnp.einsum("jks,s->jk", model.j_shapedirs, c)


def shaped_rest(
    model: SMPLXModel, params: SMPLXParams
) -> tuple[Float[Array, "V 3"], Float[Array, "J 3"]]:
    """Steps 2–3: shaped rest vertices ``T + S·[β, ψ]`` and regressed rest joints."""
    c = _blend_coeffs(model, params)
    v_shaped = model.v_template_cm + (c @ model.shapedirs_cm).reshape(3, -1)
    return v_shaped.T, _rest_joints(model, c)


def _blend_impl(x: Array, dirs: Array) -> Array:
    # the barrier keeps one product: XLA would split a product of a concatenation into one
    # product per part (betas, expression, pose feature), each writing all N values
    return jax.lax.optimization_barrier(x) @ dirs


#: ``x @ dirs`` (``x`` of shape ``(..., K)``, ``dirs`` ``(K, N)``), the blend-shape product of
#: steps 2 and 4, as a primitive with its own rules. The transpose rule computes
#: ``x̄ = (dirs · ȳᵀ)ᵀ`` with ``dirs`` in front. Under ``vmap`` JAX's rule for a matrix product
#: becomes a ``(B, N) × (N, K)`` product, and for the 506 × 31,425 blend directions XLA:CPU runs
#: that about half as fast as ``(K, N) × (N, B)`` (28 ms against 55 ms at B = 64 on the shared
#: 2-core CPU; forward + gradient of the whole forward pass 261 against 208 bodies/s in the
#: same run); the barrier keeps XLA from folding the transpose back into the slow form. The
#: tangent rule is the product itself, so forward mode (``jvp``, ``jacfwd``) works as before.
_blend_p = Primitive("jsmplx_blend")
_blend_p.def_impl(_blend_impl)
_blend_p.def_abstract_eval(
    lambda x, dirs: ShapedArray(x.shape[:-1] + dirs.shape[-1:], jnp.result_type(x, dirs))
)
mlir.register_lowering(_blend_p, mlir.lower_fun(_blend_impl, multiple_results=False))


def _blend_jvp(primals: tuple[Array, Array], tangents: tuple[Any, Any]) -> tuple[Array, Any]:
    x, dirs = primals
    dx, ddirs = tangents
    terms = [_blend_p.bind(dx, dirs)] if type(dx) is not ad.Zero else []
    if type(ddirs) is not ad.Zero:
        terms.append(_blend_p.bind(x, ddirs))
    return _blend_p.bind(x, dirs), terms[0] if len(terms) == 1 else terms[0] + terms[1]


def _blend_transpose(ct: Any, x: Any, dirs: Any) -> tuple[Array | None, Array | None]:
    if type(ct) is ad.Zero:
        return None, None
    ct2 = ct.reshape(-1, ct.shape[-1])
    if ad.is_undefined_primal(x):  # linear in x
        return jax.lax.optimization_barrier(dirs @ ct2.T).T.reshape(x.aval.shape), None
    return None, x.reshape(-1, x.shape[-1]).T @ ct2  # linear in dirs: Σ over leading dims


def _blend_batch(args: tuple[Array, Array], dims: tuple[Any, Any]) -> tuple[Array, int]:
    x, dirs = args
    bx, bd = dims
    if bd is None:  # shared directions (the usual case): the batch is one more leading dim
        return _blend_p.bind(jnp.moveaxis(x, bx, 0), dirs), 0
    dirs = jnp.moveaxis(dirs, bd, 0)
    if bx is None:
        return jnp.einsum("...k,bkn->b...n", x, dirs), 0
    return jnp.einsum("b...k,bkn->b...n", jnp.moveaxis(x, bx, 0), dirs), 0


ad.primitive_jvps[_blend_p] = _blend_jvp
ad.primitive_transposes[_blend_p] = _blend_transpose
batching.primitive_batchers[_blend_p] = _blend_batch


def _blend(x: Float[Array, " K"], dirs: Float[Array, "K N"]) -> Float[Array, " N"]:
    """``x @ dirs`` through :data:`_blend_p` (steps 2 and 4)."""
    return _blend_p.bind(x, dirs)


@functools.lru_cache(maxsize=64)
def _levels(
    parents: tuple[int, ...],
) -> tuple[tuple[tuple[np.ndarray, np.ndarray | None], ...], np.ndarray]:
    """The tree by depth (static): per level below the root, its joints and the index of each
    one's parent within the level above (``None`` where the parents are that whole level, in
    order); and ``pos``, the row of every joint in the level-by-level stacking of the joints,
    so that ``stacked[pos]`` is in joint order."""
    depth = [0] * len(parents)
    for j in range(1, len(parents)):
        depth[j] = depth[parents[j]] + 1
    order = [np.array([0], dtype=np.int32)]
    levels = []
    for d in range(1, max(depth) + 1):
        js = np.array([j for j in range(len(parents)) if depth[j] == d], dtype=np.int32)
        above = {int(j): i for i, j in enumerate(order[-1])}
        idx = np.array([above[parents[j]] for j in js], dtype=np.int32)
        same = idx.size == len(above) and np.array_equal(idx, np.arange(idx.size))
        levels.append((js, None if same else idx))
        order.append(js)
    pos = np.empty(len(parents), dtype=np.int32)
    pos[np.concatenate(order)] = np.arange(len(parents), dtype=np.int32)
    return tuple(levels), pos


def _mat3(a: Array, b: Array) -> Array:
    """``a @ b`` for stacks of 3×3 matrices as one elementwise product and sum: XLA fuses it
    into one loop, where a batched ``dot`` of 3×3 blocks is a slow call per block on a CPU."""
    return jnp.sum(a[..., :, :, None] * b[..., None, :, :], axis=-2)


def _matvec3(a: Array, x: Array) -> Array:
    """``a @ x`` for stacks of 3×3 matrices and 3-vectors (elementwise, as :func:`_mat3`)."""
    return jnp.sum(a * x[..., None, :], axis=-1)


def rigid_transforms(
    rotations: Float[Array, "J 3 3"], rest_joints: Float[Array, "J 3"], parents: tuple[int, ...]
) -> tuple[Float[Array, "J 3"], Float[Array, "J 3 4"]]:
    """Step 5: the kinematic chain.

    World transform of joint j: ``G_j = G_parent(j) · [R_j | J_j − J_parent(j)]``, evaluated one
    tree level at a time (a statically unrolled loop over the ~11 levels of the SMPL-X tree):
    each level's parents are gathered from the level above only, the 3×3 products are
    elementwise (:func:`_mat3`), and the levels are put back into joint order by one static
    gather at the end (no scatter per level). Returns posed joints ``G_j[:3, 3]`` and the
    skinning transforms ``[R | t − R·J_rest]`` that map rest space to posed space.
    """
    par = np.array(parents[1:], dtype=np.int32)
    rel = jnp.concatenate([rest_joints[:1], rest_joints[1:] - rest_joints[par]], axis=0)
    levels, pos = _levels(parents)
    rot_l, trans_l = [rotations[:1]], [rel[:1]]
    for js, idx in levels:
        rp = rot_l[-1] if idx is None else rot_l[-1][idx]
        tp = trans_l[-1] if idx is None else trans_l[-1][idx]
        rot_l.append(_mat3(rp, rotations[js]))
        trans_l.append(_matvec3(rp, rel[js]) + tp)
    rot = jnp.concatenate(rot_l)[pos]
    trans = jnp.concatenate(trans_l)[pos]
    skin_t = trans - _matvec3(rot, rest_joints)
    return trans, jnp.concatenate([rot, skin_t[:, :, None]], axis=-1)


def _skin_rows(
    weights: Float[Array, "V J"], transforms: Float[Array, "J 3 4"], rows: Float[Array, "3 V"]
) -> Float[Array, "3 V"]:
    """Step 5 on coordinate-major points ``rows = [x; y; z]``.

    The blended transforms are 12 rows over the vertices, ``(12, J) · (J, V)``: under ``vmap``
    one ``(B·12, J) × (J, V)`` product with contiguous rows. The 3×4 products are then one
    elementwise loop over whole rows (no per-vertex 3×4 matmuls, no strided access), and so are
    their reverse-mode products.
    """
    t = transforms.reshape(transforms.shape[0], 12).T @ weights.T
    x, y, z = rows[0], rows[1], rows[2]
    return jnp.stack([t[4 * a] * x + t[4 * a + 1] * y + t[4 * a + 2] * z + t[4 * a + 3]
                      for a in range(3)])  # fmt: skip


def _skin_blocks(
    weights: Float[Array, "V J"], transforms: Float[Array, "J 3 4"], rows: Float[Array, "3 V"]
) -> Float[Array, "3 V"]:
    """Step 5 as :func:`_skin_rows`, with the 12 blended rows viewed as a ``(3, 4, V)`` block:
    the same products in the same order, so the values are bit for bit those of
    :func:`_skin_rows` (tested). Only the reverse pass differs. Here the cotangent of the blended
    transforms is one elementwise product over the block. In :func:`_skin_rows` it is a chain of
    twelve padded row slices summed one after the other. On the 2-core CPU this form's
    forward + gradient of the whole forward pass is about 8 % faster at B = 64
    (benchmarks/RESULTS.md, "Full-mesh skinning as a (3, 4, V) block"). :func:`forward` uses it.
    The fit's vertex-subset path (:func:`skin`) keeps :func:`_skin_rows`, so the fits'
    gradients, and with them every recorded fit, are unchanged."""
    t = (transforms.reshape(transforms.shape[0], 12).T @ weights.T).reshape(3, 4, -1)
    return t[:, 0] * rows[0] + t[:, 1] * rows[1] + t[:, 2] * rows[2] + t[:, 3]


def skin(
    weights: Float[Array, "V J"], transforms: Float[Array, "J 3 4"], points: Float[Array, "V 3"]
) -> Float[Array, "V 3"]:
    """Step 5: linear blend skinning ``v' = Σ_j w_vj (R_j v + t_j)``."""
    return _skin_rows(weights, transforms, points.T).T


def landmarks(
    vertices: Float[Array, "V 3"],
    faces: Int[Array, "F 3"],
    face_idx: Int[Array, " L"],
    bary: Float[Array, "L 3"],
) -> Float[Array, "L 3"]:
    """Step 6: landmarks as barycentric combinations of the corners of their triangles."""
    corners = vertices[faces[face_idx]]
    return jnp.einsum("lcd,lc->ld", corners, bary)


def dynamic_contour_rows(pose: Float[Array, " P3"]) -> Int[Array, ""]:
    """Step 7: row of the 79×17 contour table for the head's yaw.

    The rotations of the neck chain are multiplied (``R0·R3·R6·R9·R12``), the y angle is
    ``atan2(−R20, sqrt(R00² + R10²))`` in degrees, negated, rounded half to even and capped at
    +39; rows 0..39 hold 0..39 degrees, rows 40..78 hold −1..−39, row 78 everything below.
    """
    chain = (12, 9, 6, 3, 0)
    rots = rodrigues(pose.reshape(-1, 3)[np.array(chain)])
    rel = rots[0]
    for k in range(1, len(chain)):
        rel = rots[k] @ rel
    sy = jnp.sqrt(rel[0, 0] ** 2 + rel[1, 0] ** 2)
    yaw = jnp.arctan2(-rel[2, 0], sy)
    deg = jnp.round(jnp.minimum(-yaw * 180.0 / np.pi, 39.0)).astype(jnp.int32)
    neg = jnp.where(deg < -39, 78, 39 - deg)
    return jnp.where(deg < 0, neg, deg)


def forward(model: SMPLXModel, params: SMPLXParams) -> SMPLXOutput:
    """SMPL-X forward pass, REFERENCE §3 steps 1–8, for one body.

    Traced: every array of ``params`` and ``model``. Static: the counts and flags of ``model``
    (betas, PCA components, contour, tree), so one compiled program serves all bodies of a
    model. Pure: returns new arrays. Differentiable (forward and reverse mode) in every
    parameter and in the model's arrays; Rodrigues is exact at zero rotation.
    """
    pose = full_pose(model, params)
    c = _blend_coeffs(model, params)
    rots = rodrigues(pose.reshape(-1, 3))
    eye = jnp.eye(3, dtype=rots.dtype)
    pose_feature = (rots[1:] - eye).reshape(-1)
    # steps 2 and 4 on coordinate-major rows [x; y; z] of the vertices (see _skin_rows
    # and _skin_blocks)
    offsets = _blend(jnp.concatenate([c, pose_feature]), model.blend_cm)
    v_posed = model.v_template_cm + offsets.reshape(3, -1)
    joints, transforms = rigid_transforms(rots, _rest_joints(model, c), model.parents)
    t = _field(params.transl, 3, v_posed.dtype, "transl")
    # the translation is added in the skinning loop; landmarks are then taken from the
    # translated vertices and corrected by t·(1 − Σ bary), equal to adding t afterwards
    vertices = (_skin_blocks(model.lbs_weights, transforms, v_posed) + t[:, None]).T

    out = [joints + t, vertices[model.vertex_joint_ids]]
    if model.kind == "smplx":
        out.append(
            _landmarks_t(vertices, model.faces, model.lmk_faces_idx, model.lmk_bary_coords, t)
        )
        if model.use_face_contour:
            row = dynamic_contour_rows(pose)
            out.append(
                _landmarks_t(
                    vertices,
                    model.faces,
                    model.dynamic_lmk_faces_idx[row],
                    model.dynamic_lmk_bary_coords[row],
                    t,
                )
            )
    return SMPLXOutput(vertices=vertices, joints=jnp.concatenate(out, axis=0), full_pose=pose)


def _landmarks_t(
    vertices: Float[Array, "V 3"],
    faces: Int[Array, "F 3"],
    face_idx: Int[Array, " L"],
    bary: Float[Array, "L 3"],
    t: Float[Array, " 3"],
) -> Float[Array, "L 3"]:
    """Translated landmarks from translated vertices: ``Σ b (v + t) + t (1 − Σ b)``."""
    return landmarks(vertices, faces, face_idx, bary) + (1 - jnp.sum(bary, -1))[:, None] * t
