"""The body model as an immutable pytree, and the reader of the official model files.

``load_model`` reads SMPL-X (55 joints), SMPL+H (52) and SMPL (24) files in the official
``.npz`` / ``.pkl`` layouts (REFERENCE §1) with plain numpy, outside ``jit``, and returns a
:class:`SMPLXModel` whose arrays are ready for :func:`jsmplx.forward`.
"""

from __future__ import annotations

import os
import pathlib
import pickle
import sys
import zipfile
from collections.abc import Mapping, Sequence
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from ._safe_pickle import UnsafePickleError, load_array_pickle

__all__ = [
    "SMPLXModel",
    "ModelFileError",
    "load_model",
    "VERTEX_JOINT_NAMES",
    "SMPLX_VERTEX_IDS",
    "SMPLH_VERTEX_IDS",
    "JOINT_NAMES",
    "SMPLX_PARENTS",
]

#: The 21 vertex joints appended after the model joints, in output order (REFERENCE §2).
VERTEX_JOINT_NAMES: tuple[str, ...] = (
    "nose", "reye", "leye", "rear", "lear",
    "LBigToe", "LSmallToe", "LHeel", "RBigToe", "RSmallToe", "RHeel",
    "lthumb", "lindex", "lmiddle", "lring", "lpinky",
    "rthumb", "rindex", "rmiddle", "rring", "rpinky",
)  # fmt: skip

#: Official SMPL-X vertex ids of the vertex joints.
SMPLX_VERTEX_IDS: dict[str, int] = dict(
    nose=9120, reye=9929, leye=9448, rear=616, lear=6,
    LBigToe=5770, LSmallToe=5780, LHeel=8846, RBigToe=8463, RSmallToe=8474, RHeel=8635,
    lthumb=5361, lindex=4933, lmiddle=5058, lring=5169, lpinky=5286,
    rthumb=8079, rindex=7669, rmiddle=7794, rring=7905, rpinky=8022,
)  # fmt: skip

#: Official SMPL / SMPL+H vertex ids of the vertex joints (6,890-vertex topology).
SMPLH_VERTEX_IDS: dict[str, int] = dict(
    nose=332, reye=6260, leye=2800, rear=4071, lear=583,
    LBigToe=3216, LSmallToe=3226, LHeel=3387, RBigToe=6617, RSmallToe=6624, RHeel=6787,
    lthumb=2746, lindex=2319, lmiddle=2445, lring=2556, lpinky=2673,
    rthumb=6191, rindex=5782, rmiddle=5905, rring=6016, rpinky=6133,
)  # fmt: skip

_FINGERS = ("index", "middle", "pinky", "ring", "thumb")
#: The 55 SMPL-X joints in model order (REFERENCE §2).
JOINT_NAMES: tuple[str, ...] = (
    "pelvis", "left_hip", "right_hip", "spine1", "left_knee", "right_knee", "spine2",
    "left_ankle", "right_ankle", "spine3", "left_foot", "right_foot", "neck", "left_collar",
    "right_collar", "head", "left_shoulder", "right_shoulder", "left_elbow", "right_elbow",
    "left_wrist", "right_wrist", "jaw", "left_eye", "right_eye",
) + tuple(
    f"{side}_{f}{k}" for side in ("left", "right") for f in _FINGERS for k in (1, 2, 3)
)  # fmt: skip

#: Parent of each SMPL-X joint (-1 for the root).
SMPLX_PARENTS: tuple[int, ...] = (
    -1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 15, 15, 15,
    20, 25, 26, 20, 28, 29, 20, 31, 32, 20, 34, 35, 20, 37, 38,
    21, 40, 41, 21, 43, 44, 21, 46, 47, 21, 49, 50, 21, 52, 53,
)  # fmt: skip

_KIND_BY_JOINTS = {55: "smplx", 52: "smplh", 24: "smpl"}
_PREFIX = {"smplx": "SMPLX", "smplh": "SMPLH", "smpl": "SMPL"}


class ModelFileError(ValueError):
    """A model file is missing, unreadable, or lacks a key / has a wrong shape."""


class SMPLXModel(eqx.Module):
    """An SMPL-family body model (SMPL-X, SMPL+H or SMPL) as an immutable pytree.

    Arrays are leaves; counts that fix shapes are static fields, so two models with the same
    counts share a compiled program. ``V`` vertices, ``F`` faces, ``J`` joints, ``S`` =
    ``num_betas + num_expression_coeffs`` blend shapes, ``K`` hand PCA components, ``L`` static
    landmarks.

    The blend directions are stored once, coordinate-major (the forward pass keeps its vertices
    as three rows of ``V``): ``blend_cm`` stacks the ``S`` shape directions on the ``P = 9(J−1)``
    pose-corrective directions, ``blend_cm[k, c·V + v]``, so that steps 2 and 4 are one matrix
    product. :attr:`shapedirs_cm`, :attr:`posedirs_cm` and :attr:`posedirs` (the file's
    vertex-major ``(P, V·3)`` order) are views of it. ``shapedirs`` (the file's layout),
    ``v_template_cm``, ``j_template`` and ``j_shapedirs`` are derived by :func:`load_model` (in
    float64, rounded once); the rest joints need no product over the vertices.
    """

    v_template: Float[Array, "V 3"]
    shapedirs: Float[Array, "V 3 S"]
    blend_cm: Float[Array, "SP 3V"]
    j_regressor: Float[Array, "J V"]
    lbs_weights: Float[Array, "V J"]
    faces: Int[Array, "F 3"]
    pose_mean: Float[Array, " N"]
    left_hand_components: Float[Array, "K 45"]
    right_hand_components: Float[Array, "K 45"]
    lmk_faces_idx: Int[Array, " L"]
    lmk_bary_coords: Float[Array, "L 3"]
    dynamic_lmk_faces_idx: Int[Array, "79 17"]
    dynamic_lmk_bary_coords: Float[Array, "79 17 3"]
    vertex_joint_ids: Int[Array, " 21"]
    # derived at load time for the forward pass (same numbers, other layouts):
    v_template_cm: Float[Array, "3 V"]  # v_template.T
    j_template: Float[Array, "J 3"]  # J_regressor · v_template
    j_shapedirs: Float[Array, "J 3 S"]  # J_regressor · shapedirs: rest joints are linear in c
    parents: tuple[int, ...] = eqx.field(static=True)
    kind: str = eqx.field(static=True)
    num_betas: int = eqx.field(static=True)
    num_expression_coeffs: int = eqx.field(static=True)
    use_pca: bool = eqx.field(static=True)
    num_pca_comps: int = eqx.field(static=True)
    flat_hand_mean: bool = eqx.field(static=True)
    use_face_contour: bool = eqx.field(static=True)
    gender: str = eqx.field(static=True)

    @property
    def num_joints(self) -> int:
        """Number of skeleton joints (55, 52 or 24)."""
        return len(self.parents)

    @property
    def shapedirs_cm(self) -> Float[Array, "S 3V"]:
        """Shape and expression directions, ``shapedirs_cm[s, c·V + v] = shapedirs[v, c, s]``."""
        return self.blend_cm[: self.num_betas + self.num_expression_coeffs]

    @property
    def posedirs_cm(self) -> Float[Array, "P 3V"]:
        """Pose-corrective directions, coordinate-major: ``posedirs_cm[p, c·V + v]``."""
        return self.blend_cm[self.num_betas + self.num_expression_coeffs :]

    @property
    def posedirs(self) -> Float[Array, "P V3"]:
        """Pose-corrective directions in the file's order, ``posedirs[p, 3·v + c]``."""
        pd = self.posedirs_cm
        return pd.reshape(pd.shape[0], 3, -1).transpose(0, 2, 1).reshape(pd.shape[0], -1)

    @property
    def num_vertices(self) -> int:
        return int(self.v_template.shape[0])

    @property
    def num_body_joints(self) -> int:
        """Joints in ``body_pose``: 21 for SMPL-X / SMPL+H, 23 for SMPL."""
        return 23 if self.kind == "smpl" else 21

    @property
    def num_output_joints(self) -> int:
        """Rows of ``forward(...).joints``: 127 / 144 (SMPL-X), 73 (SMPL+H), 45 (SMPL)."""
        n = self.num_joints + 21
        if self.kind == "smplx":
            n += int(self.lmk_faces_idx.shape[0]) + (17 if self.use_face_contour else 0)
        return n

    @property
    def hand_dim(self) -> int:
        """Length of each hand-pose vector: PCA coefficients or 45 axis-angle numbers."""
        if self.kind == "smpl":
            return 0
        return self.num_pca_comps if self.use_pca else 45


def _resolve_path(path: str | os.PathLike[str], gender: str, model_type: str) -> pathlib.Path:
    p = pathlib.Path(path)
    if p.is_dir():
        prefix = _PREFIX.get(model_type.lower())
        if prefix is None:
            raise ModelFileError(f"{p}: unknown model_type {model_type!r}")
        candidates = [p / f"{prefix}_{gender.upper()}.{ext}" for ext in ("npz", "pkl")]
        candidates += [p / model_type.lower() / c.name for c in candidates]
        for c in candidates:
            if c.is_file():
                return c
        raise ModelFileError(
            f"{p}: no model file {prefix}_{gender.upper()}.npz or .pkl in this folder"
        )
    if not p.exists():
        raise ModelFileError(f"{p}: model file does not exist")
    return p


def _read_raw(path: pathlib.Path) -> dict[str, Any]:
    suffix = path.suffix.lower()
    try:
        if suffix == ".npz":
            with np.load(path, allow_pickle=False) as data:
                return {k: data[k] for k in data.files}
        if suffix == ".pkl":
            obj = load_array_pickle(path.read_bytes(), str(path))
            if not isinstance(obj, Mapping):
                raise ModelFileError(f"{path}: the pickle holds {type(obj).__name__}, not a dict")
            return dict(obj)
    except (UnsafePickleError, ModelFileError):
        raise
    except (zipfile.BadZipFile, EOFError, OSError, pickle.UnpicklingError, ValueError) as e:
        raise ModelFileError(f"{path}: cannot read the model file ({e})") from e
    raise ModelFileError(f"{path}: unsupported model file type {suffix!r} (use .npz or .pkl)")


def _get(raw: Mapping[str, Any], key: str, path: pathlib.Path) -> np.ndarray:
    if key not in raw:
        raise ModelFileError(f"{path}: missing key '{key}'")
    value = raw[key]
    sparse = sys.modules.get("scipy.sparse")  # a sparse value comes with its module loaded
    if sparse is not None and sparse.issparse(value):
        value = value.toarray()
    try:
        return np.asarray(value)
    except Exception as e:  # noqa: BLE001 - any conversion failure is a bad file
        raise ModelFileError(f"{path}: key '{key}' is not an array ({e})") from e


def _check_shape(
    arr: np.ndarray, shape: Sequence[int | None], key: str, path: pathlib.Path
) -> None:
    ok = arr.ndim == len(shape) and all(
        s is None or s == n for s, n in zip(shape, arr.shape, strict=True)
    )
    if not ok:
        want = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
        raise ModelFileError(f"{path}: key '{key}' has shape {arr.shape}, expected {want}")


def _vertex_ids(
    vertex_ids: Mapping[str, int] | Sequence[int] | None,
    raw: Mapping[str, Any],
    kind: str,
    num_vertices: int,
    path: pathlib.Path,
) -> np.ndarray:
    if vertex_ids is None and "vertex_joint_ids" in raw:
        ids = np.asarray(raw["vertex_joint_ids"]).astype(np.int64).reshape(-1)
    elif vertex_ids is None:
        table = SMPLX_VERTEX_IDS if kind == "smplx" else SMPLH_VERTEX_IDS
        ids = np.array([table[n] for n in VERTEX_JOINT_NAMES], dtype=np.int64)
    elif isinstance(vertex_ids, Mapping):
        missing = [n for n in VERTEX_JOINT_NAMES if n not in vertex_ids]
        if missing:
            raise ModelFileError(f"{path}: vertex_ids lacks {', '.join(missing)}")
        ids = np.array([int(vertex_ids[n]) for n in VERTEX_JOINT_NAMES], dtype=np.int64)
    else:
        ids = np.asarray(vertex_ids, dtype=np.int64).reshape(-1)
    if ids.shape != (21,):
        raise ModelFileError(f"{path}: vertex joint ids have shape {ids.shape}, expected (21,)")
    if ids.min() < 0 or ids.max() >= num_vertices:
        raise ModelFileError(
            f"{path}: vertex joint ids out of range for a {num_vertices}-vertex model "
            "(a non-official body needs vertex_ids=...)"
        )
    return ids


def _coordinate_major(dirs: np.ndarray, out: np.ndarray, block: int = 256) -> None:
    """Write blend directions ``dirs[v, c, k]`` (the file's layout) into ``out[k, c·V + v]``
    (coordinate-major, :attr:`SMPLXModel.blend_cm`), cast to ``out``'s dtype in the same
    pass (one rounding, as a cast of the float64 values). The transposition goes in blocks of
    ``block`` vertices: a whole-array strided copy of the 10,475 × 3 × 486 pose directions
    took 0.6 s in a warm process and 1.3 s in a fresh one on the 2-core CPU, the blocked one
    0.07 s and 0.7 s."""
    nv, nc, nk = dirs.shape
    view = out.reshape(nk, nc, nv)
    for s in range(0, nv, block):
        view[:, :, s : s + block] = dirs[s : s + block].transpose(2, 1, 0)


def load_model(
    path: str | os.PathLike[str],
    *,
    gender: str = "neutral",
    num_betas: int = 10,
    num_expression_coeffs: int = 10,
    use_pca: bool = True,
    num_pca_comps: int = 6,
    flat_hand_mean: bool = False,
    use_face_contour: bool = False,
    vertex_ids: Mapping[str, int] | Sequence[int] | None = None,
    model_type: str = "smplx",
    dtype: Any = jnp.float32,
) -> SMPLXModel:
    """Read an official SMPL-X / SMPL+H / SMPL model file into a :class:`SMPLXModel`.

    ``path`` is a file (``.npz`` or ``.pkl``) or a folder holding
    ``{SMPLX,SMPLH,SMPL}_{GENDER}.npz|pkl`` (chosen by ``model_type``). The options mean what
    they mean for the PyTorch ``smplx.SMPLX`` layer: the first ``num_betas`` shape directions
    and ``num_expression_coeffs`` expression directions are kept (expression directions start
    at index 300 in v1.1 files and at 10 in v1.0 files with 20 directions), ``use_pca`` with
    ``num_pca_comps`` hand components, ``flat_hand_mean`` drops the mean hand pose,
    ``use_face_contour`` appends the 17 dynamic contour landmarks. ``vertex_ids`` (a name -> id
    mapping or 21 ids in :data:`VERTEX_JOINT_NAMES` order) overrides the official vertex joints;
    a file with a ``vertex_joint_ids`` key supplies its own. The kind of model is taken from the
    joint count of ``kintree_table``. Plain numpy; do not call under ``jit``.

    Raises :class:`ModelFileError` (naming the file and key) for a missing file or key, a wrong
    shape or an unsupported layout, and ``UnsafePickleError`` for a pickle naming anything but
    numpy / scipy / chumpy array types.
    """
    p = _resolve_path(path, gender, model_type)
    raw = _read_raw(p)

    v_template = _get(raw, "v_template", p).astype(np.float64)
    _check_shape(v_template, (None, 3), "v_template", p)
    nv = v_template.shape[0]
    kintree = _get(raw, "kintree_table", p)
    _check_shape(kintree, (2, None), "kintree_table", p)
    nj = kintree.shape[1]
    kind = _KIND_BY_JOINTS.get(nj)
    if kind is None:
        raise ModelFileError(
            f"{p}: key 'kintree_table' has {nj} joints; supported layouts have 55 (SMPL-X), "
            "52 (SMPL+H) or 24 (SMPL)"
        )
    parents_raw = kintree[0].astype(np.int64)
    parents_raw[parents_raw >= nj] = -1  # root sentinel 4294967295
    parents = tuple(int(x) for x in parents_raw)
    if parents[0] != -1 or any(not (0 <= parents[i] < i) for i in range(1, nj)):
        raise ModelFileError(f"{p}: key 'kintree_table' is not a tree in topological order")

    faces = _get(raw, "f", p).astype(np.int64)
    _check_shape(faces, (None, 3), "f", p)
    if faces.min() < 0 or faces.max() >= nv:
        raise ModelFileError(f"{p}: key 'f' indexes vertices outside 0..{nv - 1}")

    shapedirs_all = _get(raw, "shapedirs", p)
    if shapedirs_all.ndim == 2:
        shapedirs_all = shapedirs_all[:, :, None]
    _check_shape(shapedirs_all, (nv, 3, None), "shapedirs", p)
    ndirs = shapedirs_all.shape[-1]
    if kind == "smplx":
        if ndirs >= 400:
            n_shape_avail, expr_start, n_expr_avail = 300, 300, ndirs - 300
        elif ndirs >= 20:
            n_shape_avail, expr_start, n_expr_avail = 10, 10, ndirs - 10
        else:
            raise ModelFileError(
                f"{p}: key 'shapedirs' has {ndirs} directions; SMPL-X files have 20 (v1.0) "
                "or 400 (v1.1)"
            )
        nb = min(num_betas, n_shape_avail)
        ne = min(num_expression_coeffs, n_expr_avail)
        shapedirs = np.concatenate(
            [shapedirs_all[..., :nb], shapedirs_all[..., expr_start : expr_start + ne]], axis=-1
        )
    else:
        nb = min(num_betas, ndirs)
        ne = 0
        shapedirs = shapedirs_all[..., :nb]

    posedirs = _get(raw, "posedirs", p)
    npose = 9 * (nj - 1)
    _check_shape(posedirs, (nv, 3, npose), "posedirs", p)

    j_regressor = _get(raw, "J_regressor", p)
    _check_shape(j_regressor, (nj, nv), "J_regressor", p)
    weights = _get(raw, "weights", p)
    _check_shape(weights, (nv, nj), "weights", p)

    nbody = 23 if kind == "smpl" else 21
    n_pose = 3 * nj
    pose_mean = np.zeros(n_pose)
    k = num_pca_comps if use_pca else 45
    comps_l = np.zeros((0, 45))
    comps_r = np.zeros((0, 45))
    if kind != "smpl":
        comps = {}
        for side in ("l", "r"):
            c = _get(raw, f"hands_components{side}", p)
            _check_shape(c, (None, 45), f"hands_components{side}", p)
            m = _get(raw, f"hands_mean{side}", p).reshape(-1)
            _check_shape(m, (45,), f"hands_mean{side}", p)
            if use_pca and not (1 <= k <= c.shape[0]):
                raise ModelFileError(
                    f"{p}: num_pca_comps={k} but 'hands_components{side}' has {c.shape[0]} rows"
                )
            comps[side] = c[:k] if use_pca else np.zeros((0, 45))
            if not flat_hand_mean:
                start = 3 * (1 + nbody + (3 if kind == "smplx" else 0)) + (45 if side == "r" else 0)
                pose_mean[start : start + 45] = m
        comps_l, comps_r = comps["l"], comps["r"]

    lmk_idx = np.zeros((0,), np.int64)
    lmk_bary = np.zeros((0, 3))
    dyn_idx = np.zeros((79, 17), np.int64)
    dyn_bary = np.zeros((79, 17, 3))
    if kind == "smplx":
        lmk_idx = _get(raw, "lmk_faces_idx", p).astype(np.int64).reshape(-1)
        lmk_bary = _get(raw, "lmk_bary_coords", p)
        _check_shape(lmk_bary, (lmk_idx.shape[0], 3), "lmk_bary_coords", p)
        if use_face_contour:
            dyn_idx = _get(raw, "dynamic_lmk_faces_idx", p).astype(np.int64)
            _check_shape(dyn_idx, (79, 17), "dynamic_lmk_faces_idx", p)
            dyn_bary = _get(raw, "dynamic_lmk_bary_coords", p)
            _check_shape(dyn_bary, (79, 17, 3), "dynamic_lmk_bary_coords", p)
        for key, idx in (("lmk_faces_idx", lmk_idx), ("dynamic_lmk_faces_idx", dyn_idx)):
            if idx.size and (idx.min() < 0 or idx.max() >= faces.shape[0]):
                raise ModelFileError(f"{p}: key '{key}' indexes faces outside the mesh")

    vids = _vertex_ids(vertex_ids, raw, kind, nv, p)

    # cast in numpy, then transfer with device_put: jnp.asarray / a cast inside JAX compile one
    # small program per array shape (~50 ms each on a CPU, most of the model's loading time)
    np_dtype = jax.dtypes.canonicalize_dtype(dtype)

    def f(a: np.ndarray) -> Array:
        return jax.device_put(np.asarray(a, dtype=np_dtype))  # = via float64: one rounding

    def i(a: np.ndarray) -> Array:
        return jax.device_put(np.asarray(a, dtype=np.int32))

    sd64 = shapedirs.astype(np.float64)
    jr64 = j_regressor.astype(np.float64)
    blend_cm = np.empty((shapedirs.shape[-1] + npose, 3 * nv), np_dtype)
    _coordinate_major(shapedirs, blend_cm[: shapedirs.shape[-1]])
    _coordinate_major(posedirs, blend_cm[shapedirs.shape[-1] :])
    return SMPLXModel(
        v_template=f(v_template),
        shapedirs=f(shapedirs),
        blend_cm=jax.device_put(blend_cm),
        j_regressor=f(j_regressor),
        lbs_weights=f(weights),
        faces=i(faces),
        pose_mean=f(pose_mean),
        left_hand_components=f(comps_l),
        right_hand_components=f(comps_r),
        lmk_faces_idx=i(lmk_idx),
        lmk_bary_coords=f(lmk_bary),
        dynamic_lmk_faces_idx=i(dyn_idx),
        dynamic_lmk_bary_coords=f(dyn_bary),
        vertex_joint_ids=i(vids),
        v_template_cm=f(v_template.T),
        j_template=f(jr64 @ v_template),
        j_shapedirs=f(np.einsum("jv,vks->jks", jr64, sd64)),
        parents=parents,
        kind=kind,
        num_betas=nb,
        num_expression_coeffs=ne,
        use_pca=bool(use_pca) and kind != "smpl",
        num_pca_comps=k if use_pca else 0,
        flat_hand_mean=bool(flat_hand_mean),
        use_face_contour=bool(use_face_contour) and kind == "smplx",
        gender=gender.lower(),
    )
