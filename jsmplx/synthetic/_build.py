"""Generate the procedural body and write it as official-layout model files, cached.

:func:`generate_arrays` runs the whole pipeline for a :class:`BodySpec` (implicit surface →
marching cubes → decimation → rig → blend shapes → landmarks) and returns the SMPL-X arrays;
:func:`layout_arrays` derives the SMPL+H (52 joints) and SMPL (24 joints) files from the same
body; :func:`model_path` returns the cached file, generating all three on first use (or when
the generator version stored in the file differs) and writing each atomically.
"""

from __future__ import annotations

import os
import pathlib
import tempfile
import time

import numpy as np

from . import _face, _shape
from ._spec import (
    FLOOR_Y,
    GENDER_SPECS,
    JOINT_NAMES,
    PARENTS,
    SHAPE_TRAITS,
    BodySpec,
    build_design,
)

__all__ = [
    "GENERATOR_VERSION",
    "GENDER_VERSION",
    "CACHE_FORMAT",
    "cache_dir",
    "generate_arrays",
    "gendered_arrays",
    "layout_arrays",
    "model_path",
    "trait_betas",
    "write_models",
]

#: Bump whenever the generated arrays change; cached files with another version are remade.
GENERATOR_VERSION = "2"
#: Version of the male / female bodies derived from the neutral one (``gendered_arrays``);
#: their files store ``f"{GENERATOR_VERSION}.g{GENDER_VERSION}"``.
GENDER_VERSION = "3"

#: Version of how the cache stores the arrays (not what they are): "2" keeps ``posedirs`` in
#: float32. The stand-in's pose directions are all zero, so float32 holds them exactly, and a
#: model load inflates 61 MB instead of 122 MB (0.40–0.64 s → 0.25 s for ``load_model`` on the
#: 2-core CPU). Cache files of an older format are rewritten; the shipped file is not a cache.
CACHE_FORMAT = "2"

#: Official SMPL-X face count; the decimation aims at it so timings transfer.
TARGET_FACES = 20908
#: Grid spacing of the implicit surface (metres); fine enough to keep 4 mm finger gaps open.
VOXEL = 0.0025

_ROOT = 4294967295  # root-parent sentinel of kintree_table
_FILES = {"smplx": "SMPLX", "smplh": "SMPLH", "smpl": "SMPL"}
_IDX = {n: i for i, n in enumerate(JOINT_NAMES)}


def _kintree(parents) -> np.ndarray:
    row = np.array([_ROOT if p < 0 else p for p in parents], np.int64)
    return np.stack([row, np.arange(len(parents), dtype=np.int64)])


def generate_arrays(spec: BodySpec | None = None) -> dict[str, np.ndarray]:
    """Build the SMPL-X model arrays of the procedural body described by ``spec``.

    Keys are those of an official v1.0 ``SMPLX_*.npz`` (REFERENCE §1) plus ``vertex_joint_ids``
    (21,), ``face_parts`` (F,), ``joint_names``, ``shape_trait_names``, ``shape_trait_to_betas``
    (the matrix U of ``_shape``: betas = U.T @ traits), ``expression_names``, ``smpl_hand_joints``
    (2, 3) and ``generator_version``. ``posedirs`` are zeros: the stand-in has no pose correctives.
    """
    from . import _mesh, _rig  # here: trimesh and scipy are needed to generate only
    from ._sdf import body_sdf

    spec = BodySpec() if spec is None else spec
    t0 = time.perf_counter()
    d = build_design(spec)
    node = body_sdf(d)
    s = d.scale
    pad = 0.012 * s
    lo = np.array([-0.92 * s, FLOOR_Y - pad, -0.17 * s])
    hi = np.array([0.92 * s, FLOOR_Y + 1.70 * s + pad, 0.23 * s])
    lo = lo + VOXEL * np.array([0.31, 0.37, 0.43])  # keep grid samples off flat faces (the sole)
    v, f, stats = _mesh.mesh_sdf(node, lo, hi, VOXEL * s, TARGET_FACES)
    t_mesh = time.perf_counter()

    labels = _rig.hard_labels(d, node, v)
    weights = _rig.skinning_weights(labels, v, f)
    regressor = _rig.joint_regressor(v, d.joints)
    parts = _rig.face_parts(weights, f)
    vids = _rig.vertex_joint_ids(d, v, labels)

    shape, _, trait_u = _shape.shape_directions(spec, v, weights)
    head = np.isin(labels, [_IDX[n] for n in ("head", "jaw", "left_eye", "right_eye")])
    expr = _shape.expression_directions(d, v, head)
    hands = _shape.hand_pca(d)

    lmk_f, lmk_b = _face.static_landmarks(d, v, f)
    q = (v - d.joint("head")) / (spec.head_size * s) + np.array([0.0, 1.51, -0.01])
    nose = (np.abs(q[:, 0]) < 0.02) & (q[:, 1] > 1.525)
    jaw_line = head & (q[:, 2] > -0.01) & (q[:, 1] < 1.555) & ~nose
    dyn_f, dyn_b = _face.dynamic_contour(d, v, f, jaw_line)

    nv = len(v)
    out = {
        "v_template": v,
        "f": f.astype(np.uint32),
        "shapedirs": np.concatenate([shape, expr], axis=2),
        "posedirs": np.zeros((nv, 3, 9 * 54)),
        "J_regressor": regressor,
        "weights": weights,
        "kintree_table": _kintree(PARENTS),
        **hands,
        "lmk_faces_idx": lmk_f.astype(np.uint32),
        "lmk_bary_coords": lmk_b,
        "dynamic_lmk_faces_idx": dyn_f.astype(np.uint32),
        "dynamic_lmk_bary_coords": dyn_b,
        "vertex_joint_ids": vids,
        "face_parts": parts,
        "joint_names": np.array(JOINT_NAMES),
        "shape_trait_names": np.array([n for n, _ in SHAPE_TRAITS]),
        "shape_trait_std": np.array([sd for _, sd in SHAPE_TRAITS]),
        "shape_trait_to_betas": trait_u,
        "expression_names": np.array(_shape.EXPRESSION_NAMES),
        "smpl_hand_joints": np.stack([d.points["left_hand"], d.points["right_hand"]]),
        "generator_version": np.array(GENERATOR_VERSION),
    }
    t_end = time.perf_counter()
    out["generation_stats"] = np.array(
        [t_mesh - t0, t_end - t_mesh, stats["mc_vertices"], stats["mc_faces"],
         stats["decimation_attempts"]]
    )  # fmt: skip
    return out


def gendered_arrays(neutral: dict[str, np.ndarray], gender: str) -> dict[str, np.ndarray]:
    """The SMPL-X arrays of the male or female body, with the topology of ``neutral``.

    The neutral rest surface is carried to the design of ``GENDER_SPECS[gender]`` by the
    weight-blended bone similarities of ``_shape.carry`` (the mechanism of the shape traits),
    so faces, skinning weights, landmarks, the contour table and the vertex joints are shared.
    The joint regressor is refitted to the gendered skeleton, the shape directions are the PCA of
    the traits moved about the gendered mean (directions of its own), and the hand PCA is that of
    the gendered hand; the expression fields are kept. Deterministic; a few seconds.
    """
    from . import _rig

    spec = GENDER_SPECS[gender]
    d0, d1 = build_design(GENDER_SPECS["neutral"]), build_design(spec)
    w = neutral["weights"]
    v = _shape.carry(d0, d1, neutral["v_template"], w)
    shape, _, trait_u = _shape.shape_directions(spec, v, w)
    expr = neutral["shapedirs"][:, :, len(SHAPE_TRAITS) :]
    out = dict(neutral)
    out.update(
        v_template=v,
        shapedirs=np.concatenate([shape, expr], axis=2),
        J_regressor=_rig.joint_regressor(v, d1.joints),
        shape_trait_to_betas=trait_u,
        smpl_hand_joints=np.stack([d1.points["left_hand"], d1.points["right_hand"]]),
        generator_version=np.array(_version(gender)),
        **_shape.hand_pca(d1),
    )
    out.pop("generation_stats", None)
    return out


def _version(gender: str) -> str:
    return GENERATOR_VERSION if gender == "neutral" else f"{GENERATOR_VERSION}.g{GENDER_VERSION}"


def _merge_weights(w: np.ndarray, groups: list[list[int]]) -> np.ndarray:
    return np.stack([w[:, g].sum(1) for g in groups], 1)


def layout_arrays(body: dict[str, np.ndarray], layout: str) -> dict[str, np.ndarray]:
    """The arrays of one layout ("smplx", "smplh" or "smpl") from the SMPL-X arrays.

    SMPL+H keeps joints 0–21 and the 30 finger joints (jaw and eyes fold into the head); SMPL
    keeps joints 0–21 and adds a hand joint per side at the knuckles, which takes the finger
    weights. The mesh, shape directions and vertex joints are shared; regressor rows are those
    of SMPL-X (plus, for SMPL, rows for the two hand joints).
    """
    from . import _rig

    if layout == "smplx":
        return dict(body)
    head = _IDX["head"]
    v, w, reg = body["v_template"], body["weights"], body["J_regressor"]
    groups: list[list[int]] = [[j] for j in range(22)]
    groups[head] = [head, _IDX["jaw"], _IDX["left_eye"], _IDX["right_eye"]]
    common = {
        k: body[k]
        for k in ("v_template", "f", "vertex_joint_ids", "generator_version", "shape_trait_names",
                  "shape_trait_std", "shape_trait_to_betas")
    }  # fmt: skip
    common["shapedirs"] = body["shapedirs"][:, :, :10]
    if layout == "smplh":
        groups += [[j] for j in range(25, 55)]
        parents = list(PARENTS[:22]) + [p if p < 22 else p - 3 for p in PARENTS[25:]]
        names = list(JOINT_NAMES[:22]) + list(JOINT_NAMES[25:])
        reg_rows = np.concatenate([reg[:22], reg[25:]])
        extra = {k: body[k] for k in ("hands_componentsl", "hands_componentsr",
                                      "hands_meanl", "hands_meanr")}  # fmt: skip
    elif layout == "smpl":
        groups += [list(range(25, 40)), list(range(40, 55))]
        parents = list(PARENTS[:22]) + [20, 21]
        names = list(JOINT_NAMES[:22]) + ["left_hand", "right_hand"]
        hands = body["smpl_hand_joints"]
        reg_rows = np.concatenate([reg[:22], _rig.joint_regressor(v, hands)])
        extra = {}
    else:
        raise ValueError(f"unknown layout {layout!r}; use 'smplx', 'smplh' or 'smpl'")
    weights = _merge_weights(w, groups)
    nj = len(parents)
    return {
        **common,
        **extra,
        "posedirs": np.zeros((len(v), 3, 9 * (nj - 1))),
        "J_regressor": reg_rows,
        "weights": weights,
        "kintree_table": _kintree(parents),
        "face_parts": _rig.face_parts(weights, body["f"].astype(np.int64)),
        "joint_names": np.array(names),
    }


def cache_dir() -> pathlib.Path:
    """Folder of the generated files: ``$JSMPLX_CACHE`` or ``~/.cache/jsmplx``, then models/."""
    root = os.environ.get("JSMPLX_CACHE") or os.path.join(
        os.path.expanduser("~"), ".cache", "jsmplx"
    )
    return pathlib.Path(root) / "models"


def _path(layout: str, gender: str) -> pathlib.Path:
    return cache_dir() / layout / f"{_FILES[layout]}_{gender.upper()}.npz"


def _current(
    path: pathlib.Path, version: str = GENERATOR_VERSION, cache_format: str | None = CACHE_FORMAT
) -> bool:
    """Whether ``path`` holds arrays of generator ``version`` (and, unless ``cache_format`` is
    None, was written in the cache's current :data:`CACHE_FORMAT`)."""
    try:
        with np.load(path, allow_pickle=False) as data:
            if str(data["generator_version"]) != version:
                return False
            return cache_format is None or str(data["cache_format"]) == cache_format
    except (OSError, KeyError, ValueError, EOFError):
        return False


def _write_atomic(path: pathlib.Path, arrays: dict[str, np.ndarray]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.stem, suffix=".tmp.npz")
    try:
        with os.fdopen(fd, "wb") as fh:
            np.savez_compressed(fh, **arrays)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_models(body: dict[str, np.ndarray], gender: str = "neutral") -> dict[str, pathlib.Path]:
    """Write the three layouts of ``body`` into the cache; returns their paths.

    The files hold the official keys and shapes; ``posedirs`` is stored in float32 (exact for
    the stand-in's zero directions, :data:`CACHE_FORMAT`), where official files use float64.
    """
    paths = {}
    for layout in ("smplh", "smpl", "smplx"):  # SMPL-X last: its presence marks completion
        paths[layout] = _path(layout, gender)
        arrays = layout_arrays(body, layout)
        pd32 = arrays["posedirs"].astype(np.float32)
        if not np.array_equal(pd32, arrays["posedirs"]):
            raise ValueError("posedirs do not fit float32 exactly; the cache stores them so")
        arrays["posedirs"] = pd32
        arrays["cache_format"] = np.array(CACHE_FORMAT)
        _write_atomic(paths[layout], arrays)
    return paths


#: The neutral SMPL-X arrays as :func:`generate_arrays` makes them, shipped with the package
#: (``jsmplx/data``): generating them takes 12–16 s on the 2-core CPU, a quarter of a user's
#: first small job. Used while its stored generator version is the current one;
#: ``tests/test_synthetic.py`` checks that it equals a fresh generation.
SHIPPED_NEUTRAL = pathlib.Path(__file__).resolve().parents[1] / "data" / "procedural_neutral.npz"


def neutral_arrays() -> dict[str, np.ndarray]:
    """The neutral body's SMPL-X arrays: the shipped file (:data:`SHIPPED_NEUTRAL`) when it
    holds the current generator version, else :func:`generate_arrays`."""
    if _current(SHIPPED_NEUTRAL, cache_format=None):
        with np.load(SHIPPED_NEUTRAL, allow_pickle=False) as data:
            return {k: data[k] for k in data.files}
    return generate_arrays()


def model_path(layout: str = "smplx", gender: str = "neutral") -> pathlib.Path:
    """Path of the procedural body's model file in ``layout``, generating it on first use.

    ``layout`` is "smplx" (``SMPLX_NEUTRAL.npz``), "smplh" or "smpl"; ``gender`` "neutral",
    "male" or "female" (``SMPLX_MALE.npz`` ...: the same mesh topology, carried to the designed
    mean bodies of ``GENDER_SPECS``, see :func:`gendered_arrays`). All files of one layout sit
    in one folder, so that folder serves as a ``--model-folder``. The files load with
    ``jsmplx.load_model`` like official ones. They are regenerated when their stored generator
    version is not the current one (:data:`GENERATOR_VERSION`, plus :data:`GENDER_VERSION`
    for the gendered bodies).
    """
    if layout not in _FILES:
        raise ValueError(f"unknown layout {layout!r}; use 'smplx', 'smplh' or 'smpl'")
    g = gender.lower()
    if g not in GENDER_SPECS:
        raise ValueError(f"unknown gender {gender!r}; use 'neutral', 'male' or 'female'")
    path = _path(layout, g)
    if _current(path, _version(g)):
        return path
    if g == "neutral":
        write_models(neutral_arrays(), g)
        return path
    with np.load(model_path("smplx", "neutral"), allow_pickle=False) as data:
        neutral = {k: data[k] for k in data.files}
    write_models(gendered_arrays(neutral, g), g)
    return path


def trait_betas(path: str | os.PathLike[str] | None = None, **traits: float) -> np.ndarray:
    """Betas (10,) of a body whose named traits are ``traits`` standard deviations off the mean.

    E.g. ``trait_betas(stature=2.0)`` is a body two standard deviations (14 cm) taller; trait
    names and their standard deviations are in ``SHAPE_TRAITS``. Reads the trait-to-beta matrix
    of the generated file (``path``, default :func:`model_path`).
    """
    p = pathlib.Path(path) if path is not None else model_path()
    with np.load(p, allow_pickle=False) as data:
        names = [str(x) for x in data["shape_trait_names"]]
        u = data["shape_trait_to_betas"]
    s = np.zeros(len(names))
    for k, val in traits.items():
        if k not in names:
            raise ValueError(f"unknown trait {k!r}; traits are {', '.join(names)}")
        s[names.index(k)] = val
    return u.T @ s
