"""Atomic output files and the per-person output layout.

Every file is written to a temporary sibling (``.<name>.<random>.tmp``), flushed, fsync'ed and
then renamed over the target with ``os.replace`` (atomic on POSIX and Windows), so a reader or
an interrupted run never sees a half-written file. A person counts as done only when its
done-marker exists — written last, listing the files written — and all those files are present.
The marker also records the person's fingerprint (digests of its inputs and of the settings that
shape the result, :mod:`jsmplx._resume`), so that a re-run can tell a current result from a
stale one.

Layout under the output folder (REFERENCE.md §8, names kept from the reference)::

    results/<image>/<person:03d>.pkl     plain dict of numpy arrays / floats / strings
    results/<image>/<person:03d>.npz     the same keys (strings as 0-d unicode arrays)
    results/<image>/<person:03d>.done    done-marker (JSON: files, time, fingerprint)
    meshes/<image>/<person:03d>.obj      (and .ply) the fitted mesh
    images/<image>/<person:03d>/output.png   overlay, the image's size
    images/<image>/<person:03d>/side.png     side view, same size

Mesh conventions (``mesh_convention``):

* ``"camera"`` (default): camera coordinates ``R·v + t`` (OpenCV: x right, y down, z forward),
  the frame the overlay is rendered in; meshes of several people of one image line up.
* ``"opengl"``: the same points with y and z negated (180° about x), for y-up viewers.
* ``"reference"``: what smplify-x writes — body-model vertices without the camera transform,
  rotated by 180° about x.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import io
import json
import os
import pathlib
import pickle
import tempfile
import time
from collections.abc import Iterator, Mapping
from typing import Any

import numpy as np

__all__ = [
    "MESH_CONVENTIONS",
    "atomic_write_bytes",
    "write_pickle",
    "write_npz",
    "write_json",
    "write_png",
    "write_mesh",
    "obj_bytes",
    "ply_bytes",
    "mesh_vertices",
    "person_paths",
    "read_done_marker",
    "outputs_exist",
    "file_digest",
    "path_digest",
    "json_digest",
    "write_person_result",
    "plain",
    "tmp_files",
]

MESH_CONVENTIONS = ("camera", "opengl", "reference")
"""Accepted values of ``mesh_convention`` (see the module docstring)."""

_ROT_X_180 = np.diag([1.0, -1.0, -1.0])


def atomic_write_bytes(path: str | pathlib.Path, data: bytes, fsync: bool = True) -> None:
    """Write ``data`` to ``path`` atomically (temporary file in the same folder + rename).

    Parent folders are created. On any error — ``KeyboardInterrupt`` included — the temporary
    file is removed and the previous content of ``path``, if any, is untouched.
    """
    target = pathlib.Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            if fsync:
                os.fsync(fh.fileno())
        os.replace(tmp, target)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    if fsync:  # make the rename itself durable; not possible everywhere (e.g. Windows)
        with contextlib.suppress(OSError, AttributeError):
            dfd = os.open(target.parent, os.O_RDONLY)
            try:
                os.fsync(dfd)
            finally:
                os.close(dfd)


def plain(value: Any) -> Any:
    """``value`` as plain Python / numpy objects: arrays (jax or numpy) → ``np.ndarray``,
    numpy scalars → ``float``/``int``/``bool``, containers recursively; strings unchanged.

    The result unpickles with nothing but numpy installed (no jsmplx or jax classes).
    """
    if isinstance(value, (str, bytes, bool, int, float)) or value is None:
        return value
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Mapping):
        return {str(k): plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [plain(v) for v in value]
    if hasattr(value, "__array__"):
        return np.array(value)
    raise TypeError(f"cannot store a {type(value).__name__} in a result file")


def write_pickle(path: str | pathlib.Path, obj: Mapping[str, Any]) -> None:
    """Atomically pickle a dict of plain values (see :func:`plain`), protocol 4."""
    atomic_write_bytes(path, pickle.dumps(plain(obj), protocol=4))


def write_npz(path: str | pathlib.Path, obj: Mapping[str, Any]) -> None:
    """Atomically write a dict as an uncompressed ``.npz`` loadable without ``allow_pickle``.

    Strings become 0-d unicode arrays, lists of numbers arrays, nested dicts flattened keys
    ``"outer.inner"``; ``None`` values are left out.
    """
    arrays: dict[str, np.ndarray] = {}

    def add(prefix: str, value: Any) -> None:
        if value is None:
            return
        if isinstance(value, dict):
            for k2, v2 in value.items():
                add(f"{prefix}.{k2}", v2)
            return
        arr = np.asarray(value)
        if arr.dtype == object:
            raise TypeError(f"npz key {prefix!r} is not a numeric or string array")
        arrays[prefix] = arr

    for k, v in plain(obj).items():
        add(k, v)
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    atomic_write_bytes(path, buf.getvalue())


def write_json(path: str | pathlib.Path, obj: Any, indent: int = 2) -> None:
    """Atomically write ``obj`` as UTF-8 JSON (numpy values converted; NaN/inf → ``null``)."""

    def clean(v: Any) -> Any:
        v = plain(v) if not isinstance(v, np.ndarray) else v.tolist()
        if isinstance(v, float) and not np.isfinite(v):
            return None
        if isinstance(v, dict):
            return {k: clean(x) for k, x in v.items()}
        if isinstance(v, list):
            return [clean(x) for x in v]
        if isinstance(v, np.ndarray):
            return clean(v.tolist())
        return v

    text = json.dumps(clean(obj), indent=indent, allow_nan=False) + "\n"
    atomic_write_bytes(path, text.encode("utf-8"))


def write_png(path: str | pathlib.Path, image: np.ndarray) -> None:
    """Atomically write an ``(H, W, 3)`` or ``(H, W)`` uint8 array as PNG (zlib level 1: an
    overlay on an 856 × 618 photo encodes in 46 ms against 67 ms at level 3 and 185 ms at 6,
    for a file 3 % larger; a side view's plain background compresses the same at any level)."""
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(image, np.uint8)).save(buf, format="PNG", compress_level=1)
    atomic_write_bytes(path, buf.getvalue())


@functools.lru_cache(maxsize=4)
def _obj_faces(faces_bytes: bytes, n: int) -> bytes:
    """The ``f i j k`` lines (1-based) of ``n`` faces given as raw int64 bytes; cached, as
    every person of a run shares the model's faces."""
    f = np.frombuffer(faces_bytes, np.int64).reshape(n, 3) + 1
    return (("f %d %d %d\n" * n) % tuple(f.ravel().tolist())).encode("ascii")


def obj_bytes(vertices: np.ndarray, faces: np.ndarray) -> bytes:
    """A Wavefront OBJ of a triangle mesh: one ``v x y z`` line per vertex (8 decimals) and one
    ``f i j k`` line per face (1-based), in the given order; what :func:`write_mesh` writes for
    ``.obj`` (the same text as trimesh's OBJ export, about 4x faster)."""
    v = np.asarray(vertices, np.float64).reshape(-1, 3)
    f = np.ascontiguousarray(np.asarray(faces, np.int64).reshape(-1, 3))
    head = b"# jsmplx\n"
    body = (("v %.8f %.8f %.8f\n" * len(v)) % tuple(v.ravel().tolist())).encode("ascii")
    return head + body + _obj_faces(f.tobytes(), len(f))


def ply_bytes(vertices: np.ndarray, faces: np.ndarray) -> bytes:
    """A binary little-endian PLY of a triangle mesh, what :func:`write_mesh` writes for
    ``.ply``: ``float`` x, y, z per vertex (float32) and per face a ``uchar`` count (3) and
    three ``int`` indices (int32, 0-based), in the given order. The same header and body as
    trimesh's binary PLY export but for its comment line; written here so that a run does not
    import trimesh (about 0.5 s) to save its meshes."""
    v = np.ascontiguousarray(np.asarray(vertices).reshape(-1, 3), "<f4")
    f = np.asarray(faces, np.int64).reshape(-1, 3)
    if f.size and (f.min() < 0 or f.max() >= 2**31):
        raise ValueError("ply_bytes: face indices must lie in [0, 2^31)")
    body = np.empty(len(f), dtype=[("n", "u1"), ("idx", "<i4", (3,))])
    body["n"] = 3
    body["idx"] = f
    head = (
        "ply\nformat binary_little_endian 1.0\ncomment jsmplx\n"
        f"element vertex {len(v)}\nproperty float x\nproperty float y\nproperty float z\n"
        f"element face {len(f)}\nproperty list uchar int vertex_indices\nend_header\n"
    )
    return head.encode("ascii") + v.tobytes() + body.tobytes()


def write_mesh(path: str | pathlib.Path, vertices: np.ndarray, faces: np.ndarray) -> None:
    """Atomically write a triangle mesh; the format follows the suffix (``.obj`` by
    :func:`obj_bytes`, ``.ply`` by :func:`ply_bytes`, others by trimesh). Vertex order and
    faces are kept (``process=False``)."""
    p = pathlib.Path(path)
    if p.suffix.lower() == ".obj":
        atomic_write_bytes(p, obj_bytes(vertices, faces))
        return
    if p.suffix.lower() == ".ply":
        atomic_write_bytes(p, ply_bytes(vertices, faces))
        return
    import trimesh

    mesh = trimesh.Trimesh(
        np.asarray(vertices, np.float64), np.asarray(faces, np.int64), process=False
    )
    data = mesh.export(file_type=p.suffix.lstrip(".").lower())
    atomic_write_bytes(p, data.encode("utf-8") if isinstance(data, str) else bytes(data))


def mesh_vertices(
    vertices_model: np.ndarray,
    camera_rotation: np.ndarray,
    camera_translation: np.ndarray,
    convention: str = "camera",
) -> np.ndarray:
    """Body-model vertices ``(V, 3)`` in the requested mesh convention (module docstring).

    ``camera``: ``v Rᵀ + t``; ``opengl``: that, y and z negated; ``reference``: ``v`` rotated
    180° about x, without the camera transform (what smplify-x exports).
    """
    v = np.asarray(vertices_model, np.float64)
    rot = np.asarray(camera_rotation, np.float64).reshape(3, 3)
    t = np.asarray(camera_translation, np.float64).reshape(3)
    if convention == "camera":
        return v @ rot.T + t
    if convention == "opengl":
        return (v @ rot.T + t) @ _ROT_X_180.T
    if convention == "reference":
        return v @ _ROT_X_180.T
    raise ValueError(f"unknown mesh convention {convention!r}; expected one of {MESH_CONVENTIONS}")


def person_paths(
    output_folder: str | pathlib.Path, image: str, person: int
) -> dict[str, pathlib.Path]:
    """Every output path of one person: keys ``pkl``, ``npz``, ``done``, ``obj``, ``ply``,
    ``overlay``, ``side``."""
    out = pathlib.Path(output_folder)
    name = f"{int(person):03d}"
    return {
        "pkl": out / "results" / image / f"{name}.pkl",
        "npz": out / "results" / image / f"{name}.npz",
        "done": out / "results" / image / f"{name}.done",
        "obj": out / "meshes" / image / f"{name}.obj",
        "ply": out / "meshes" / image / f"{name}.ply",
        "overlay": out / "images" / image / name / "output.png",
        "side": out / "images" / image / name / "side.png",
    }


def read_done_marker(
    output_folder: str | pathlib.Path, image: str, person: int
) -> dict[str, Any] | None:
    """The parsed done-marker of a person whose outputs are complete, else ``None``.

    ``None`` when the marker is missing or unreadable or any file it lists is missing (a run
    cut short between files leaves no marker, so that person is redone).
    """
    paths = person_paths(output_folder, image, person)
    try:
        marker = json.loads(paths["done"].read_text("utf-8"))
        files = marker["files"]
    except (OSError, ValueError, KeyError, TypeError):
        return None
    root = pathlib.Path(output_folder)
    if not isinstance(files, list) or not all((root / str(f)).is_file() for f in files):
        return None
    return marker


def outputs_exist(output_folder: str | pathlib.Path, image: str, person: int) -> bool:
    """Whether a person's outputs are complete: its done-marker exists, parses, and every file
    it lists is present (see :func:`read_done_marker`)."""
    return read_done_marker(output_folder, image, person) is not None


def file_digest(path: str | pathlib.Path) -> str:
    """SHA-256 (hex) of a file's content, read in 1 MiB blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def path_digest(path: str | pathlib.Path) -> str:
    """SHA-256 (hex) of a file, or of a folder's files (relative names and contents, sorted);
    ``"missing:<path>"`` when nothing is there (the reader of the path reports that error)."""
    p = pathlib.Path(path)
    if p.is_file():
        return file_digest(p)
    if not p.is_dir():
        return f"missing:{p}"
    h = hashlib.sha256()
    for f in sorted(q for q in p.rglob("*") if q.is_file()):
        h.update(f"{f.relative_to(p).as_posix()}\0{file_digest(f)}\0".encode())
    return h.hexdigest()


def json_digest(obj: Any) -> str:
    """SHA-256 (hex) of ``obj`` as canonical JSON (sorted keys, plain values; see
    :func:`plain`)."""
    text = json.dumps(plain(obj), sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def write_person_result(
    output_folder: str | pathlib.Path,
    image_stem: str,
    person_idx: int,
    result_dict: Mapping[str, Any],
    vertices: np.ndarray | None,
    faces: np.ndarray | None,
    overlay_png: np.ndarray | None,
    side_png: np.ndarray | None = None,
    write_ply: bool = True,
    fingerprint: Mapping[str, str] | None = None,
) -> list[pathlib.Path]:
    """Write all files of one person, then its done-marker; returns the paths written.

    ``result_dict`` goes to ``.pkl`` and ``.npz``; ``vertices`` (already in the chosen mesh
    convention, see :func:`mesh_vertices`) with ``faces`` to ``.obj`` (and ``.ply``);
    ``overlay_png`` / ``side_png`` (uint8 images) to ``output.png`` / ``side.png``. ``None``
    parts are skipped. An existing done-marker is removed first, so a person being rewritten
    is never reported done with a mix of old and new files. ``fingerprint`` (digests of the
    person's inputs and settings, :func:`jsmplx._resume.Fingerprints.of`) goes into the marker.
    """
    paths = person_paths(output_folder, image_stem, person_idx)
    root = pathlib.Path(output_folder)
    with contextlib.suppress(FileNotFoundError):
        paths["done"].unlink()
    written: list[pathlib.Path] = []
    write_pickle(paths["pkl"], result_dict)
    written.append(paths["pkl"])
    write_npz(paths["npz"], result_dict)
    written.append(paths["npz"])
    if vertices is not None and faces is not None:
        write_mesh(paths["obj"], vertices, faces)
        written.append(paths["obj"])
        if write_ply:
            write_mesh(paths["ply"], vertices, faces)
            written.append(paths["ply"])
    if overlay_png is not None:
        write_png(paths["overlay"], overlay_png)
        written.append(paths["overlay"])
    if side_png is not None:
        write_png(paths["side"], side_png)
        written.append(paths["side"])
    marker: dict[str, Any] = {
        "files": [p.relative_to(root).as_posix() for p in written],
        "time": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    if fingerprint is not None:
        marker["fingerprint"] = dict(fingerprint)
    write_json(paths["done"], marker)
    return written


def tmp_files(folder: str | pathlib.Path) -> Iterator[pathlib.Path]:
    """Leftover temporary files of :func:`atomic_write_bytes` under ``folder`` (should be none
    after any run, interrupted or not)."""
    return (p for p in pathlib.Path(folder).rglob(".*.tmp") if p.is_file())
