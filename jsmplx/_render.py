"""Overlay rendering without OpenGL: a vectorised z-buffer rasteriser in numpy.

Camera convention (the one the fit uses, REFERENCE.md §6): a pinhole at the origin looking
down **+z**, x to the right, y **down** (OpenCV). A camera-frame point ``(X, Y, Z)`` with
``Z > 0`` lies in front of the camera and lands at pixel ``u = fx·X/Z + cx``,
``v = fy·Y/Z + cy``; integer pixel coordinates are pixel *centres* (column ``u``, row ``v``),
the same coordinates as the OpenPose keypoints. Triangles with a vertex at ``Z <= near`` are
dropped (no clipping).

Rasterisation works by scanline spans: for every pixel row of a triangle's bounding box, the
triangle's edge functions (barycentric coordinates ``b_i = (A_i u + B_i v + C_i) / 2·area``,
affine in ``u`` along the row) give the interval of covered pixel centres. The candidate
pixels of all spans are generated at once with ``np.repeat`` and the nearest depth wins per
pixel. Depth and barycentrics are perspective-correct (``1/Z`` is affine in screen space).
Work is chunked so that memory stays bounded for large triangles. Shading is two-sided Lambert
with smooth, area-weighted vertex normals and a light near the camera. A scene of several
meshes can reuse each mesh's own rasterisation, cropped to where it is visible
(:func:`crop_raster`): the scene's z-buffer is then their per-pixel nearest.
"""

from __future__ import annotations

import pathlib
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = [
    "Raster",
    "RasterCrop",
    "crop_raster",
    "project",
    "rasterize",
    "shade",
    "load_image",
    "draw_keypoints",
    "render_overlay",
    "render_side_view",
    "render_scene",
    "person_colors",
    "rotate_about_vertical",
    "MESH_COLOR",
    "GENDER_COLORS",
    "DETECTED_COLOR",
    "FITTED_COLOR",
]

MESH_COLOR = (0.62, 0.74, 0.93)
"""Base colour (RGB in [0, 1]) of the rendered body."""

GENDER_COLORS = {"neutral": (0.78, 0.78, 0.78), "male": MESH_COLOR, "female": (0.95, 0.62, 0.72)}
"""Body colour by the gender of the fitted model, as the supplementary's Figs. A.8 / A.14 tell
gendered from neutral fits: grey neutral, blue male, pink female."""

DETECTED_COLOR = (40, 220, 40)
"""Detected keypoints: filled green discs."""

FITTED_COLOR = (235, 40, 40)
"""Fitted (projected model) keypoints: red rings; a yellow line joins each pair."""

_ERROR_COLOR = (250, 220, 40)
_LIGHT = ((0.25, -0.45, -1.0), 0.3)  # shade's default light direction and ambient term
_CHUNK = 2_000_000  # candidate pixels per chunk (~100 MB of temporaries at most)


@dataclass(frozen=True)
class Raster:
    """Per-pixel result of :func:`rasterize` for an ``H × W`` image.

    ``depth`` ``(H, W)`` float64, camera Z of the visible surface (``inf`` where empty);
    ``face`` ``(H, W)`` int64 index of the visible triangle (``-1`` where empty);
    ``bary`` ``(H, W, 3)`` float64 perspective-correct barycentric coordinates (zeros where
    empty).
    """

    depth: np.ndarray
    face: np.ndarray
    bary: np.ndarray

    @property
    def mask(self) -> np.ndarray:
        """``(H, W)`` bool, ``True`` where a triangle is visible."""
        return self.face >= 0


@dataclass(frozen=True)
class RasterCrop:
    """A :class:`Raster` cut to the bounding box of its visible pixels: ``raster`` covers rows
    ``row0 … row0 + h − 1`` and columns ``col0 … col0 + w − 1`` of the full image."""

    row0: int
    col0: int
    raster: Raster


def crop_raster(raster: Raster) -> RasterCrop | None:
    """The part of ``raster`` inside the bounding box of its visible pixels (``None`` when
    nothing is visible): what :func:`render_scene` needs of a person already rasterised."""
    m = raster.mask
    rows, cols = np.nonzero(m.any(1))[0], np.nonzero(m.any(0))[0]
    if rows.size == 0:
        return None
    r = slice(rows[0], rows[-1] + 1)
    c = slice(cols[0], cols[-1] + 1)
    part = Raster(raster.depth[r, c].copy(), raster.face[r, c].copy(), raster.bary[r, c].copy())
    return RasterCrop(int(rows[0]), int(cols[0]), part)


def _composite(
    crops: list[RasterCrop | None], face_starts: np.ndarray, shape: tuple[int, int]
) -> Raster:
    """One z-buffer from the meshes' own rasterisations: per pixel the nearest mesh wins (the
    earlier one on an exact tie); its face index is offset by ``face_starts[i]``, the index of
    the mesh's first face in the concatenated face list."""
    h, w = shape
    depth = np.full((h, w), np.inf)
    face = np.full((h, w), -1, np.int64)
    bary = np.zeros((h, w, 3))
    for crop, start in zip(crops, face_starts, strict=True):
        if crop is None:
            continue
        r = crop.raster
        win = (slice(crop.row0, crop.row0 + r.depth.shape[0]),
               slice(crop.col0, crop.col0 + r.depth.shape[1]))  # fmt: skip
        near = r.depth < depth[win]
        depth[win][near] = r.depth[near]
        face[win][near] = r.face[near] + start
        bary[win][near] = r.bary[near]
    return Raster(depth, face, bary)


def _focal_pair(focal: float | tuple[float, float] | np.ndarray) -> tuple[float, float]:
    f = np.broadcast_to(np.asarray(focal, np.float64).reshape(-1), (2,))
    return float(f[0]), float(f[1])


def project(
    points: np.ndarray,
    focal: float | tuple[float, float],
    center: tuple[float, float] | np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Pinhole projection of camera-frame points ``(N, 3)``: returns ``(uv (N, 2), Z (N,))``.

    ``u = fx·X/Z + cx``, ``v = fy·Y/Z + cy`` (see the module docstring). Points with ``Z <= 0``
    give meaningless ``uv``; callers mask them by ``Z``.
    """
    fx, fy = _focal_pair(focal)
    p = np.asarray(points, np.float64)
    z = p[:, 2]
    safe = np.where(np.abs(z) > 1e-12, z, 1e-12)
    uv = np.stack([fx * p[:, 0] / safe + center[0], fy * p[:, 1] / safe + center[1]], -1)
    return uv, z


def rasterize(
    vertices: np.ndarray,
    faces: np.ndarray,
    focal: float | tuple[float, float],
    center: tuple[float, float] | np.ndarray,
    size: tuple[int, int],
    near: float = 1e-3,
) -> Raster:
    """Z-buffer rasterisation of a triangle mesh in camera coordinates.

    ``vertices`` ``(V, 3)`` camera frame (see module docstring), ``faces`` ``(F, 3)`` int,
    ``size`` ``(W, H)``. A pixel centre on a shared edge is covered by either triangle; both
    windings are accepted (no back-face culling: the z-buffer decides).
    """
    w_img, h_img = int(size[0]), int(size[1])
    depth = np.full(h_img * w_img, np.inf)
    face_id = np.full(h_img * w_img, -1, np.int64)
    bary = np.zeros((h_img * w_img, 3))

    def result() -> Raster:
        return Raster(
            depth.reshape(h_img, w_img),
            face_id.reshape(h_img, w_img),
            bary.reshape(h_img, w_img, 3),
        )

    faces = np.asarray(faces, np.int64).reshape(-1, 3)
    if faces.shape[0] == 0 or w_img <= 0 or h_img <= 0:
        return result()
    uv, z = project(vertices, focal, center)
    # per-corner columns (c = 0, 1, 2) as 1-D arrays: element-wise numpy on them is several
    # times faster than reductions over a length-3 axis
    fc = faces.T
    u, v, zc = uv[:, 0], uv[:, 1], z
    tu, tv, tz = u[fc], v[fc], zc[fc]  # (3, F) each
    with np.errstate(invalid="ignore"):
        finite = np.isfinite(uv).all(1)
        ok = (tz > near).all(0) & finite[fc].all(0)
        x0 = np.ceil(np.minimum(np.minimum(tu[0], tu[1]), tu[2])).clip(0, w_img)
        x1 = np.floor(np.maximum(np.maximum(tu[0], tu[1]), tu[2])).clip(-1, w_img - 1)
        y0 = np.ceil(np.minimum(np.minimum(tv[0], tv[1]), tv[2])).clip(0, h_img)
        y1 = np.floor(np.maximum(np.maximum(tv[0], tv[1]), tv[2])).clip(-1, h_img - 1)
    ok &= (x1 >= x0) & (y1 >= y0)
    # Edge functions: b_i = (A_i u + B_i v + C_i) / area2 for the edge opposite vertex i.
    area2 = (tu[1] - tu[0]) * (tv[2] - tv[0]) - (tu[2] - tu[0]) * (tv[1] - tv[0])
    ok &= np.abs(area2) > 1e-12
    idx = np.nonzero(ok)[0]
    if idx.size == 0:
        return result()
    tu, tv, tz, area2 = tu[:, idx], tv[:, idx], tz[:, idx], area2[idx]
    j, k = [1, 2, 0], [2, 0, 1]
    coef_a = (tv[j] - tv[k]) / area2
    coef_b = (tu[k] - tu[j]) / area2
    coef_c = (tu[j] * tv[k] - tu[k] * tv[j]) / area2
    inv_z = 1.0 / tz
    eps = 1e-9
    # Scanline spans: for each triangle row y, b_i(x) = A_i x + K_i is affine in x, so the
    # covered pixels form one interval [xl, xr] bounded by the three half-planes b_i >= -eps.
    fy0 = y0[idx].astype(np.int64)
    heights = y1[idx].astype(np.int64) - fy0 + 1
    row_face = np.repeat(np.arange(idx.size), heights)
    row_y = fy0[row_face] + (
        np.arange(row_face.size) - np.repeat(np.cumsum(heights) - heights, heights)
    )
    ra = [np.repeat(coef_a[i], heights) for i in range(3)]
    rk = [np.repeat(coef_b[i], heights) * row_y + np.repeat(coef_c[i], heights) for i in range(3)]
    lo = np.full(row_face.size, -np.inf)
    hi = np.full(row_face.size, np.inf)
    flat_out = np.zeros(row_face.size, bool)
    with np.errstate(divide="ignore", invalid="ignore"):
        for a, kk in zip(ra, rk, strict=True):
            bound = (-eps - kk) / a
            np.maximum(lo, np.where(a > 0, bound, -np.inf), out=lo)
            np.minimum(hi, np.where(a < 0, bound, np.inf), out=hi)
            flat_out |= (a == 0) & (kk < -eps)
    xl = np.maximum(np.ceil(lo), np.repeat(x0[idx], heights))
    xr = np.minimum(np.floor(hi), np.repeat(x1[idx], heights))
    counts = np.where(flat_out, 0.0, np.clip(xr - xl + 1, 0, None)).astype(np.int64)
    xl = np.where(counts > 0, xl, 0).astype(np.int64)
    # Perspective-correct weights b_i / Z_i at the span start, and their step per pixel.
    row_iz = [np.repeat(inv_z[i], heights) for i in range(3)]
    bz_start = [(ra[i] * xl + rk[i]) * row_iz[i] for i in range(3)]
    bz_step = [ra[i] * row_iz[i] for i in range(3)]
    del ra, rk, row_iz
    ends = np.cumsum(counts)
    start_row = 0
    n_rows = counts.size
    while start_row < n_rows:
        base = ends[start_row] - counts[start_row]
        stop = max(int(np.searchsorted(ends, base + _CHUNK, side="right")), start_row + 1)
        n = counts[start_row:stop]
        total = int(n.sum())
        if total:
            span = slice(start_row, stop)
            dx = (np.arange(total) - np.repeat(ends[span] - n - base, n)).astype(np.float64)
            rows = np.repeat(np.arange(start_row, stop), n)
            iz = (np.repeat(bz_start[0][span], n) + np.repeat(bz_step[0][span], n) * dx) + (
                np.repeat(bz_start[1][span], n) + np.repeat(bz_step[1][span], n) * dx
            )
            iz += np.repeat(bz_start[2][span], n) + np.repeat(bz_step[2][span], n) * dx
            d = np.where(iz > 0, 1.0 / np.where(iz > 0, iz, 1.0), np.inf)
            pix = np.repeat(row_y[span] * w_img + xl[span], n) + dx.astype(np.int64)
            # Nearest candidate per pixel, against the depth buffer so far: after the
            # unbuffered minimum, a candidate wins iff its depth is the pixel's new minimum
            # (ties at shared edges pick either triangle; both are correct).
            before = depth[pix]
            np.minimum.at(depth, pix, d)
            win = np.nonzero((d == depth[pix]) & (d < before))[0]
            pw, rw, dw, xw = pix[win], rows[win], d[win], dx[win]
            face_id[pw] = idx[row_face[rw]]
            bary[pw] = np.clip(
                np.stack([bz_start[i][rw] + bz_step[i][rw] * xw for i in range(3)], -1)
                * dw[:, None],
                0.0,
                None,
            )
        start_row = stop
    return result()


def _vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals ``(V, 3)`` (zero-area faces contribute nothing)."""
    v = np.asarray(vertices, np.float64)
    fn = np.cross(v[faces[:, 1]] - v[faces[:, 0]], v[faces[:, 2]] - v[faces[:, 0]])
    # sum over the faces at each vertex: one bincount over all (corner, axis) entries
    # (np.add.at per corner is about 10x slower)
    flat = (faces * 3)[:, :, None] + np.arange(3)  # (F, corner, axis) → index into vn.ravel()
    weights = np.broadcast_to(fn[:, None, :], flat.shape)
    vn = np.bincount(flat.ravel(), weights.ravel(), minlength=v.size).reshape(v.shape)
    norm = np.linalg.norm(vn, axis=1, keepdims=True)
    return vn / np.where(norm > 1e-20, norm, 1.0)


def shade(
    raster: Raster,
    vertices: np.ndarray,
    faces: np.ndarray,
    color: tuple[float, float, float] = MESH_COLOR,
    light_dir: tuple[float, float, float] = _LIGHT[0],
    ambient: float = _LIGHT[1],
) -> np.ndarray:
    """Two-sided Lambert shading of a :class:`Raster`: ``(H, W, 3)`` float in [0, 1].

    ``intensity = ambient + (1 − ambient)·|n·l|`` with ``n`` the interpolated vertex normal and
    ``l`` the unit ``light_dir`` (camera frame, pointing from the surface to the light; the
    default is slightly above and right of the camera). Empty pixels are 0.
    """
    h, w = raster.face.shape
    out = np.zeros((h, w, 3))
    m = raster.mask
    out[m] = _shade_visible(raster, vertices, faces, color, (light_dir, ambient))
    return out


def _shade_visible(
    raster: Raster, vertices: np.ndarray, faces: np.ndarray, color: Any, light: Any = None
) -> np.ndarray:
    """:func:`shade` at the visible pixels of ``raster`` only: ``(raster.mask.sum(), 3)``;
    ``light`` is ``(light_dir, ambient)``, :func:`shade`'s defaults when ``None``."""
    light_dir, ambient = _LIGHT if light is None else light
    m = raster.mask
    faces = np.asarray(faces, np.int64).reshape(-1, 3)
    if not m.any():
        return np.zeros((0, 3))
    vn = _vertex_normals(vertices, faces)
    fid = raster.face[m]
    n = np.einsum("pk,pkd->pd", raster.bary[m], vn[faces[fid]])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-20)
    lvec = np.asarray(light_dir, np.float64)
    lvec = lvec / np.linalg.norm(lvec)
    inten = ambient + (1.0 - ambient) * np.abs(n @ lvec)
    return inten[:, None] * np.asarray(color)[None, :]


def _blend(image: np.ndarray, m: np.ndarray, rgb: np.ndarray, alpha: float) -> np.ndarray:
    """``image`` (uint8) with ``alpha·rgb + (1 − alpha)·image`` at the pixels ``m``; ``rgb``
    ``(m.sum(), 3)`` in [0, 1]. The other pixels are copied unchanged."""
    out = np.array(image, np.uint8, copy=True)
    base = out[m].astype(np.float64) / 255.0
    out[m] = np.clip(np.round((alpha * rgb + (1.0 - alpha) * base) * 255.0), 0, 255)
    return out


def load_image(path: str | pathlib.Path) -> np.ndarray:
    """An image file as ``(H, W, 3)`` uint8 RGB, EXIF orientation applied (as OpenCV does)."""
    from PIL import Image, ImageOps

    with Image.open(path) as img:
        img = ImageOps.exif_transpose(img)
        return np.asarray(img.convert("RGB"), np.uint8).copy()


def draw_keypoints(
    image: np.ndarray,
    detected: np.ndarray | None,
    fitted: np.ndarray | None = None,
    conf_threshold: float = 0.0,
    radius: int | None = None,
) -> np.ndarray:
    """Draw detected vs fitted 2D keypoints on ``image`` ``(H, W, 3)`` uint8 (a copy).

    ``detected`` ``(K, 3)`` rows ``(x, y, conf)``: points with ``conf > conf_threshold`` are
    green discs. ``fitted`` ``(K, 2)`` (same order): red rings for those same points, joined to
    their detection by a yellow line (the residual). ``radius`` defaults to ~0.5% of the
    smaller image side (at least 2 px).
    """
    from skimage import draw

    out = np.array(image, np.uint8, copy=True)
    h, w = out.shape[:2]
    r = radius if radius is not None else max(2, int(round(min(h, w) / 200)))
    if detected is None:
        return out
    det = np.asarray(detected, np.float64)
    use = np.isfinite(det).all(1) & (det[:, 2] > conf_threshold)
    fit = None if fitted is None else np.asarray(fitted, np.float64)[:, :2]
    if fit is not None:
        use_fit = use & np.isfinite(fit).all(1)
        for i in np.nonzero(use_fit)[0]:
            (x0, y0), (x1, y1) = det[i, :2], fit[i]
            if max(abs(x0), abs(y0), abs(x1), abs(y1)) > 1e6:
                continue
            rr, cc = draw.line(int(round(y0)), int(round(x0)), int(round(y1)), int(round(x1)))
            keep = (rr >= 0) & (rr < h) & (cc >= 0) & (cc < w)
            out[rr[keep], cc[keep]] = _ERROR_COLOR
    rr, cc = _disks(det[use, 1], det[use, 0], r, (h, w))
    out[rr, cc] = DETECTED_COLOR
    if fit is not None:
        ring = use & np.isfinite(fit).all(1)
        ring[ring] = np.abs(fit[ring]).max(1) <= 1e6
        rows = np.round(fit[ring, 1]).astype(np.int64)
        cols = np.round(fit[ring, 0]).astype(np.int64)
        for dr in (0, 1):
            sr, sc = draw.circle_perimeter(0, 0, r + 1 + dr)
            rr, cc = (rows[:, None] + sr).ravel(), (cols[:, None] + sc).ravel()
            keep = (rr >= 0) & (rr < h) & (cc >= 0) & (cc < w)
            out[rr[keep], cc[keep]] = FITTED_COLOR
    return out


def _disks(
    rows: np.ndarray, cols: np.ndarray, radius: float, shape: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray]:
    """The pixels of discs of ``radius`` at the (sub-pixel) centres ``(rows, cols)``, clipped
    to ``shape``: the pixels of ``skimage.draw.disk`` for each centre, all at once (pixel
    ``(i, j)`` is inside when ``((i − r₀)/ρ)² + ((j − c₀)/ρ)² < 1``, tested, as scikit-image
    does, in coordinates relative to the clipped corner of the disc's bounding box)."""
    rows, cols = np.asarray(rows, np.float64), np.asarray(cols, np.float64)
    if rows.size == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    h, w = shape
    r0 = np.maximum(np.ceil(rows - radius).astype(np.int64), 0)
    c0 = np.maximum(np.ceil(cols - radius).astype(np.int64), 0)
    r1 = np.minimum(np.floor(rows + radius).astype(np.int64), h - 1)
    c1 = np.minimum(np.floor(cols + radius).astype(np.int64), w - 1)
    k = np.arange(int(np.ceil(2 * radius)) + 2, dtype=np.float64)
    dr = (k[None, :] - (rows - r0)[:, None]) / radius  # (N, K) row offsets, relative
    dc = (k[None, :] - (cols - c0)[:, None]) / radius
    inside = dr[:, :, None] ** 2 + dc[:, None, :] ** 2 < 1
    inside &= (r0[:, None] + k.astype(np.int64) <= r1[:, None])[:, :, None]
    inside &= (c0[:, None] + k.astype(np.int64) <= c1[:, None])[:, None, :]
    n, a, b = np.nonzero(inside)
    return r0[n] + a, c0[n] + b


def render_overlay(
    image: np.ndarray | None,
    vertices: np.ndarray,
    faces: np.ndarray,
    focal: float | tuple[float, float],
    center: tuple[float, float] | np.ndarray,
    size: tuple[int, int] | None = None,
    keypoints: np.ndarray | None = None,
    fitted_2d: np.ndarray | None = None,
    alpha: float = 0.8,
    color: tuple[float, float, float] = MESH_COLOR,
    raster: Raster | None = None,
) -> np.ndarray:
    """The shaded mesh blended over ``image``, keypoints drawn: ``(H, W, 3)`` uint8.

    ``vertices`` are in camera coordinates. ``image`` ``(H, W, 3)`` uint8 or ``None`` (then a
    mid-grey background of ``size`` ``(W, H)``). Where the mesh is visible the result is
    ``alpha·shaded + (1 − alpha)·image``. ``keypoints`` / ``fitted_2d`` are passed to
    :func:`draw_keypoints` (only points with positive confidence are drawn). ``color`` is the
    body's base colour (see :data:`GENDER_COLORS`). ``raster``: the mesh's :func:`rasterize`
    with this camera and image size when the caller has it (the command line keeps it for the
    frame's scene picture); computed here when ``None``.
    """
    if image is None:
        if size is None:
            raise ValueError("render_overlay needs an image or a size")
        image = np.full((int(size[1]), int(size[0]), 3), 128, np.uint8)
    h, w = image.shape[:2]
    ras = rasterize(vertices, faces, focal, center, (w, h)) if raster is None else raster
    m = ras.mask
    out = _blend(image, m, _shade_visible(ras, vertices, faces, color), alpha)
    return draw_keypoints(out, keypoints, fitted_2d)


def rotate_about_vertical(vertices: np.ndarray, degrees: float = 90.0) -> np.ndarray:
    """Rotate camera-frame ``vertices`` about the vertical (camera y) axis through their
    centroid, by ``degrees`` (positive turns +z towards +x)."""
    v = np.asarray(vertices, np.float64)
    c = v.mean(0)
    a = np.radians(degrees)
    rot = np.array([[np.cos(a), 0.0, np.sin(a)], [0.0, 1.0, 0.0], [-np.sin(a), 0.0, np.cos(a)]])
    return (v - c) @ rot.T + c


def render_side_view(
    vertices: np.ndarray,
    faces: np.ndarray,
    focal: float | tuple[float, float],
    center: tuple[float, float] | np.ndarray,
    size: tuple[int, int],
    degrees: float = 90.0,
    background: tuple[int, int, int] = (255, 255, 255),
    color: tuple[float, float, float] = MESH_COLOR,
) -> np.ndarray:
    """The mesh turned by ``degrees`` about the vertical axis through its centroid, seen by the
    same camera, on a plain background: ``(H, W, 3)`` uint8 of ``size`` ``(W, H)``."""
    v = rotate_about_vertical(vertices, degrees)
    ras = rasterize(v, faces, focal, center, size)
    m = ras.mask
    out = np.empty((*m.shape, 3), np.uint8)
    out[...] = np.clip(np.round(np.asarray(background, np.float64)), 0, 255).astype(np.uint8)
    rgb = _shade_visible(ras, v, faces, color)
    out[m] = np.clip(np.round(rgb * 255.0), 0, 255)
    return out


def person_colors(n: int) -> np.ndarray:
    """``(n, 3)`` distinct body colours (RGB in [0, 1]) for the persons of a scene: the
    :data:`MESH_COLOR` first, then hues spaced by the golden angle at the same saturation."""
    import colorsys

    h0, s0, v0 = colorsys.rgb_to_hsv(*MESH_COLOR)
    return np.asarray(
        [colorsys.hsv_to_rgb((h0 + 0.381966 * i) % 1.0, max(s0, 0.45), v0) for i in range(n)]
    ).reshape(n, 3)


def render_scene(
    image: np.ndarray | None,
    meshes: list[tuple[np.ndarray, np.ndarray]],
    focal: float | tuple[float, float],
    center: tuple[float, float] | np.ndarray,
    size: tuple[int, int] | None = None,
    colors: np.ndarray | None = None,
    alpha: float = 0.8,
    crops: Sequence[RasterCrop | None] | None = None,
) -> np.ndarray:
    """All persons of one image in one z-buffer, blended over ``image``: ``(H, W, 3)`` uint8.

    ``meshes`` are ``(vertices (V_i, 3) camera frame, faces (F_i, 3))`` pairs seen by one camera
    (``focal``, ``center``). The meshes are concatenated (faces offset by the vertices before
    them) and rasterised once, so a nearer person hides a farther one pixel by pixel; each
    person is shaded as in :func:`render_overlay` in its own colour (:func:`person_colors`).

    ``crops``: per mesh, its own rasterisation with this camera and image size when the caller
    has it (:func:`crop_raster` of :func:`rasterize`; ``None`` for a mesh to rasterise here).
    The z-buffer is then the per-pixel nearest of the persons' own buffers, the same as
    rasterising all meshes at once up to which person wins an exact depth tie.
    """
    if image is None:
        if size is None:
            raise ValueError("render_scene needs an image or a size")
        image = np.full((int(size[1]), int(size[0]), 3), 128, np.uint8)
    h, w = image.shape[:2]
    if not meshes:
        return np.array(image, np.uint8, copy=True)
    verts, faces, owner = [], [], []
    offset = 0
    for i, (v, f) in enumerate(meshes):
        v = np.asarray(v, np.float64).reshape(-1, 3)
        f = np.asarray(f, np.int64).reshape(-1, 3)
        verts.append(v)
        faces.append(f + offset)
        owner.append(np.full(f.shape[0], i))
        offset += v.shape[0]
    v_all, f_all, who = np.concatenate(verts), np.concatenate(faces), np.concatenate(owner)
    if crops is not None and len(crops) != len(meshes):
        raise ValueError(f"render_scene got {len(crops)} crops for {len(meshes)} meshes")
    if crops is None:
        ras = rasterize(v_all, f_all, focal, center, (w, h))
    else:
        own = [
            c
            if c is not None
            else crop_raster(rasterize(verts[i], meshes[i][1], focal, center, (w, h)))
            for i, c in enumerate(crops)
        ]
        starts = np.cumsum([0] + [len(f) for f in faces[:-1]])
        ras = _composite(own, starts, (h, w))
    m = ras.mask
    gray = _shade_visible(ras, v_all, f_all, (1.0, 1.0, 1.0))
    cols = person_colors(len(meshes)) if colors is None else np.asarray(colors, np.float64)
    return _blend(image, m, gray * cols[who[ras.face[m]]], alpha)
