"""The numpy rasteriser against a brute-force ray caster, projection conventions, overlays."""

from __future__ import annotations

import time

import numpy as np
import pytest
import trimesh

from jsmplx import _render as R


def _brute_force(
    vertices: np.ndarray, faces: np.ndarray, f: float, c: tuple[float, float], size: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray]:
    """Depth and face per pixel by casting the ray of every pixel centre against every
    triangle (Möller–Trumbore in 3D: independent of the screen-space edge functions)."""
    w, h = size
    depth = np.full((h, w), np.inf)
    face = np.full((h, w), -1)
    p0, p1, p2 = (vertices[faces[:, i]] for i in range(3))
    e1, e2 = p1 - p0, p2 - p0
    for y in range(h):
        for x in range(w):
            d = np.array([(x - c[0]) / f, (y - c[1]) / f, 1.0])  # ray through the pixel, Z = 1
            pv = np.cross(d, e2)
            det = (e1 * pv).sum(1)
            ok = np.abs(det) > 1e-14
            inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
            tv = -p0
            a = (tv * pv).sum(1) * inv
            qv = np.cross(tv, e1)
            b = (qv @ d) * inv
            s = (e2 * qv).sum(1) * inv  # ray parameter = camera Z because d_z = 1
            hit = ok & (a >= 0) & (b >= 0) & (a + b <= 1) & (s > 0)
            if hit.any():
                k = np.argmin(np.where(hit, s, np.inf))
                depth[y, x], face[y, x] = s[k], k
    return depth, face


def _scene() -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(3)
    s = trimesh.creation.icosphere(subdivisions=1)
    v1 = s.vertices * [0.5, 0.8, 0.4] + rng.normal(scale=0.03, size=s.vertices.shape)
    v1 = v1 + [0.1, 0.0, 3.0]
    tri = np.array([[-0.9, -0.6, 2.4], [0.2, 0.9, 3.8], [0.8, -0.7, 2.9]])  # cuts the sphere
    v = np.vstack([v1, tri])
    faces = np.vstack([s.faces, [[len(v1), len(v1) + 1, len(v1) + 2]]])
    return v, faces


def test_rasterizer_matches_brute_force_ray_casting() -> None:
    v, faces = _scene()
    f, c, size = 60.0, (23.7, 18.2), (48, 36)
    ras = R.rasterize(v, faces, f, c, size)
    depth, face = _brute_force(v, faces, f, c, size)
    assert ras.mask.sum() > 500
    # measured: the coverage and the visible triangle agree at every one of the 1728 pixels
    # (669 covered); a pixel centre within rounding of an edge could differ, none does here
    np.testing.assert_array_equal(ras.mask, face >= 0)
    both = ras.mask & (face >= 0)
    np.testing.assert_allclose(ras.depth[both], depth[both], rtol=1e-9, atol=1e-9)
    np.testing.assert_array_equal(ras.face[both], face[both])


def test_barycentrics_are_perspective_correct() -> None:
    v, faces = _scene()
    f, c, size = 40.0, (24.0, 18.0), (48, 36)
    ras = R.rasterize(v, faces, f, c, size)
    m = ras.mask
    ys, xs = np.nonzero(m)
    tri = faces[ras.face[m]]
    p3 = np.einsum("pk,pkd->pd", ras.bary[m], v[tri])  # 3D point from the barycentrics
    np.testing.assert_allclose(ras.bary[m].sum(1), 1.0, atol=1e-9)
    np.testing.assert_allclose(p3[:, 2], ras.depth[m], rtol=1e-9)
    np.testing.assert_allclose(f * p3[:, 0] / p3[:, 2] + c[0], xs, atol=1e-6)
    np.testing.assert_allclose(f * p3[:, 1] / p3[:, 2] + c[1], ys, atol=1e-6)


def test_projection_convention_y_down_and_nearest_wins() -> None:
    # A point above the optical axis (Y < 0 in the OpenCV camera) lands in the upper half.
    uv, z = R.project(np.array([[0.5, -1.0, 5.0]]), 100.0, (50.0, 40.0))
    np.testing.assert_allclose(uv[0], [60.0, 20.0])
    assert z[0] == 5.0
    near = np.array([[-1, -1, 2.0], [1, -1, 2.0], [0, 1, 2.0]])
    far = near * [3, 3, 1] + [0, 0, 4.0]
    for order in ([near, far], [far, near]):
        v = np.vstack(order)
        ras = R.rasterize(v, np.array([[0, 1, 2], [3, 4, 5]]), 20.0, (16, 16), (32, 32))
        nearest = 0 if order[0] is near else 1
        assert ras.face[16, 16] == nearest and ras.depth[16, 16] == pytest.approx(2.0)
    # Triangles behind the camera or degenerate are skipped.
    behind = near * [1, 1, -1]
    ras = R.rasterize(
        np.vstack([behind, [[0, 0, 1], [0, 0, 1], [0, 0, 1]]]),
        np.array([[0, 1, 2], [3, 4, 5]]),
        20.0,
        (16, 16),
        (32, 32),
    )
    assert not ras.mask.any()


def test_sphere_centre_projects_to_mask_centroid() -> None:
    s = trimesh.creation.icosphere(subdivisions=3, radius=0.3)
    centre = np.array([0.4, -0.2, 4.0])
    f, c, size = 500.0, (160.0, 120.0), (320, 240)
    ras = R.rasterize(s.vertices + centre, s.faces, f, c, size)
    ys, xs = np.nonzero(ras.mask)
    u, v = f * centre[0] / centre[2] + c[0], f * centre[1] / centre[2] + c[1]
    assert abs(xs.mean() - u) < 0.45 and abs(ys.mean() - v) < 0.45  # measured 0.30, 0.09 px
    # Apparent radius of a sphere: f·r/sqrt(Z² − r²) (tangent cone), ≈ area of the disc.
    r_px = f * 0.3 / np.sqrt(centre[2] ** 2 - 0.3**2)
    assert ras.mask.sum() == pytest.approx(np.pi * r_px**2, rel=7.5e-4)  # measured 4.8e-4


def test_large_mesh_speed() -> None:
    s = trimesh.creation.icosphere(subdivisions=5)  # 10,242 vertices, 20,480 faces
    v = s.vertices * [0.3, 0.9, 0.2] + [0.0, 0.0, 3.0]  # a body-sized blob, ~200 x 600 px
    R.render_overlay(None, v, s.faces, 1000.0, (500, 500), (1000, 1000))  # first-call costs
    cpu = []
    for _ in range(3):  # the fastest of 3: the test machine's cores are shared
        t0 = time.process_time()
        img = R.render_overlay(None, v, s.faces, 1000.0, (500, 500), (1000, 1000))
        cpu.append(time.process_time() - t0)
    assert img.shape == (1000, 1000, 3)
    # measured after the first call: 0.15-0.18 s CPU per overlay (quiet 2-core machine); the
    # first call took 1.07 s, which is why it is left out
    assert min(cpu) < 1.5 * 0.18, f"overlay of a 20k-face mesh at 1000x1000 took {cpu} s CPU"


def test_overlay_blend_keypoints_and_side_view() -> None:
    s = trimesh.creation.icosphere(subdivisions=2, radius=0.5)
    v = s.vertices * [0.6, 1.0, 0.3] + [0.0, 0.0, 5.0]
    w, h = 120, 90
    bg = np.zeros((h, w, 3), np.uint8)
    bg[..., 2] = 200
    det = np.array([[10.0, 10.0, 0.9], [100.0, 70.0, 0.8], [50.0, 50.0, 0.0]])
    fit = np.array([[14.0, 12.0], [96.0, 74.0], [5.0, 5.0]])
    out = R.render_overlay(
        bg, v, s.faces, 100.0, (w / 2, h / 2), keypoints=det, fitted_2d=fit, alpha=0.8
    )
    assert out.shape == (h, w, 3) and out.dtype == np.uint8
    ras = R.rasterize(v, s.faces, 100.0, (w / 2, h / 2), (w, h))
    centre = out[h // 2, w // 2].astype(int)
    # the mesh covers and tints the centre: measured red 117 over a background of 0
    assert ras.mask[h // 2, w // 2] and centre[0] > 78
    assert tuple(out[5, 115]) == (0, 0, 200)  # background untouched away from everything
    assert tuple(out[10, 10]) == R.DETECTED_COLOR and tuple(out[70, 100]) == R.DETECTED_COLOR
    ring = out[12, 14 + 3]  # radius 2 default + 1 → ring at 3 px from the fitted point
    assert tuple(ring) == R.FITTED_COLOR
    assert tuple(out[50, 50]) != R.DETECTED_COLOR  # zero confidence: not drawn
    side = R.render_side_view(v, s.faces, 100.0, (w / 2, h / 2), (w, h))
    sm = (side != 255).any(-1)
    # The blob is 0.6 wide and 0.3 deep: turned by 90° it looks about half as wide.
    front_w = ras.mask.any(0).sum()
    side_w = sm.any(0).sum()
    assert side.shape == (h, w, 3) and 0.35 < side_w / front_w < 0.65  # measured 7 / 13 px
    np.testing.assert_allclose(R.rotate_about_vertical(v, 90.0).mean(0), v.mean(0), atol=1e-12)


def test_empty_inputs() -> None:
    ras = R.rasterize(np.zeros((0, 3)), np.zeros((0, 3), int), 10.0, (5, 5), (10, 10))
    assert not ras.mask.any() and ras.depth.shape == (10, 10)
    img = R.render_overlay(
        None, np.zeros((0, 3)), np.zeros((0, 3), int), 10.0, (5, 5), size=(10, 8)
    )
    assert img.shape == (8, 10, 3) and (img == 128).all()


def test_scene_is_one_z_buffer_over_all_persons() -> None:
    # Two "persons" that overlap on screen and interpenetrate in depth (a sphere and a triangle
    # cutting through it): the scene must show, per pixel, the person the brute-force ray
    # caster finds nearest, in that person's colour, and match each person's own overlay where
    # only that person is seen.
    v, faces = _scene()
    nv = len(v) - 3
    a = (v[:nv], faces[:-1])
    b = (v[nv:], np.array([[0, 1, 2]]))
    f, c, size = 60.0, (23.7, 18.2), (48, 36)
    bg = np.random.default_rng(1).integers(0, 255, (36, 48, 3), dtype=np.uint8)
    colors = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    scene = R.render_scene(bg, [a, b], f, c, colors=colors, alpha=1.0)
    depth, face = _brute_force(v, faces, f, c, size)
    owner = np.where(face < 0, -1, np.where(face == len(faces) - 1, 1, 0))
    inside = R.rasterize(v, faces, f, c, size).mask == (face >= 0)
    red, blue = scene[..., 0].astype(int), scene[..., 2].astype(int)
    sel = inside & (owner == 0)
    assert sel.sum() > 300 and (red[sel] > 0).all() and (blue[sel] == 0).all()
    sel = inside & (owner == 1)
    assert sel.sum() > 100 and (blue[sel] > 0).all() and (red[sel] == 0).all()
    np.testing.assert_array_equal(scene[inside & (owner < 0)], bg[inside & (owner < 0)])
    # where only person a is in view, the scene equals a's own overlay with a's colour
    only_a = R.rasterize(*b, f, c, size).face < 0
    ras_a = R.rasterize(*a, f, c, size)
    own = R.shade(ras_a, *a, color=(1.0, 0.0, 0.0))
    m = only_a & ras_a.mask
    np.testing.assert_allclose(scene[m] / 255.0, own[m], atol=1 / 255 + 1e-9)
    assert R.person_colors(3).shape == (3, 3) and len({tuple(x) for x in R.person_colors(5)}) == 5


def test_scene_from_the_persons_own_rasters_is_the_one_z_buffer() -> None:
    # The command line draws a frame's scene from the rasters of its persons' overlays
    # (cropped to each person) instead of rasterising all meshes again: the picture must be
    # the one of rasterising them at once, bit for bit, also with a person out of view and a
    # person left to be rasterised there (crop None).
    v, faces = _scene()
    nv = len(v) - 3
    a = (v[:nv], faces[:-1])
    b = (v[nv:], np.array([[0, 1, 2]]))
    gone = (v[:nv] - [0.0, 0.0, 10.0], faces[:-1])  # behind the camera: not visible
    f, c, size = 60.0, (23.7, 18.2), (48, 36)
    bg = np.random.default_rng(2).integers(0, 255, (36, 48, 3), dtype=np.uint8)
    meshes = [a, gone, b]
    crops = [R.crop_raster(R.rasterize(*m, f, c, size)) for m in meshes]
    assert crops[1] is None and crops[0] is not None
    ch, cw = crops[0].raster.depth.shape  # cropped to the person
    assert ch <= 36 and cw <= 48 and ch * cw < 36 * 48
    want = R.render_scene(bg, meshes, f, c)
    np.testing.assert_array_equal(R.render_scene(bg, meshes, f, c, crops=crops), want)
    some = [crops[0], None, None]
    np.testing.assert_array_equal(R.render_scene(bg, meshes, f, c, crops=some), want)
    with pytest.raises(ValueError, match="2 crops for 3 meshes"):
        R.render_scene(bg, meshes, f, c, crops=crops[:2])
    # a crop is placed where it was cut: its own overlay's pixels match the full raster
    full = R.rasterize(*a, f, c, size)
    r0, c0, part = crops[0].row0, crops[0].col0, crops[0].raster
    h, w = part.depth.shape
    np.testing.assert_array_equal(full.face[r0 : r0 + h, c0 : c0 + w], part.face)
    assert (full.face >= 0).sum() == (part.face >= 0).sum()
    # an overlay given the mesh's raster draws the picture it draws without it
    np.testing.assert_array_equal(
        R.render_overlay(bg, *a, f, c, raster=full), R.render_overlay(bg, *a, f, c)
    )
