"""The procedural body (jsmplx.synthetic): file structure, geometry, rig, determinism, frames."""

from __future__ import annotations

import json
import os
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

import jsmplx
from jsmplx import synthetic
from jsmplx.synthetic import _build
from jsmplx.synthetic._spec import JOINT_NAMES, build_design

J = {n: i for i, n in enumerate(JOINT_NAMES)}
HEAD_PARTS = [J["head"], J["jaw"], J["left_eye"], J["right_eye"]]


@pytest.fixture(scope="session")
def cache(tmp_path_factory) -> pathlib.Path:
    """A private cache folder (via $JSMPLX_CACHE) holding one generation for the session."""
    root = tmp_path_factory.mktemp("jsmplx_cache")
    old = os.environ.get("JSMPLX_CACHE")
    os.environ["JSMPLX_CACHE"] = str(root)
    synthetic.model_path()
    yield root
    if old is None:
        os.environ.pop("JSMPLX_CACHE", None)
    else:
        os.environ["JSMPLX_CACHE"] = old


@pytest.fixture(scope="session")
def raw(cache) -> dict[str, np.ndarray]:
    with np.load(synthetic.model_path(), allow_pickle=False) as data:
        return {k: data[k] for k in data.files}


@pytest.fixture(scope="session")
def mesh(raw) -> trimesh.Trimesh:
    return trimesh.Trimesh(raw["v_template"], raw["f"].astype(np.int64), process=False)


def test_file_layout_and_cache(cache, raw):
    path = synthetic.model_path()
    assert path == cache / "models" / "smplx" / "SMPLX_NEUTRAL.npz"
    assert path.stat().st_size < 5e6
    nv, nf = raw["v_template"].shape[0], raw["f"].shape[0]
    assert 9000 <= nv <= 12000 and 19000 <= nf <= 22000
    assert raw["shapedirs"].shape == (nv, 3, 20)
    assert raw["posedirs"].shape == (nv, 3, 486) and not raw["posedirs"].any()
    assert raw["J_regressor"].shape == (55, nv) and raw["weights"].shape == (nv, 55)
    assert raw["kintree_table"].shape == (2, 55) and raw["kintree_table"][0, 0] == 4294967295
    assert raw["lmk_faces_idx"].shape == (51,) and raw["lmk_bary_coords"].shape == (51, 3)
    assert raw["dynamic_lmk_faces_idx"].shape == (79, 17)
    assert raw["dynamic_lmk_bary_coords"].shape == (79, 17, 3)
    assert raw["vertex_joint_ids"].shape == (21,) and raw["face_parts"].shape == (nf,)
    assert str(raw["generator_version"]) == synthetic.GENERATOR_VERSION
    mtime = path.stat().st_mtime_ns
    assert synthetic.model_path() == path and path.stat().st_mtime_ns == mtime  # re-used


def test_stale_version_is_not_current(cache, tmp_path):
    arrays = dict(np.load(synthetic.model_path(), allow_pickle=False))
    arrays["generator_version"] = np.array("0-old")
    stale = tmp_path / "SMPLX_NEUTRAL.npz"
    _build._write_atomic(stale, arrays)
    assert not _build._current(stale) and _build._current(synthetic.model_path())
    with pytest.raises(ValueError, match="unknown gender 'other'"):
        synthetic.model_path(gender="other")


def test_loads_and_runs_forward(cache, raw):
    model = jsmplx.load_model(synthetic.model_path(), use_face_contour=True, dtype=jnp.float64)
    assert model.kind == "smplx" and model.num_betas == 10 and model.num_expression_coeffs == 10
    np.testing.assert_array_equal(np.asarray(model.vertex_joint_ids), raw["vertex_joint_ids"])
    out = jsmplx.forward(model, jsmplx.SMPLXParams())
    assert out.joints.shape == (144, 3) and np.isfinite(np.asarray(out.vertices)).all()
    for layout, nj in (("smplh", 52), ("smpl", 24)):
        m = jsmplx.load_model(synthetic.model_path(layout), model_type=layout)
        assert m.kind == layout and len(m.parents) == nj
        o = jsmplx.forward(m, jsmplx.SMPLXParams())
        assert o.joints.shape == (nj + 21, 3)


def test_mesh_is_closed_manifold(mesh):
    assert mesh.is_watertight and mesh.is_winding_consistent
    assert len(mesh.split(only_watertight=False)) == 1
    assert mesh.volume > 0.04  # outward normals, an adult's volume (m³)
    assert mesh.euler_number == 2  # genus 0
    height = np.ptp(mesh.vertices[:, 1])
    assert 1.65 < height < 1.75


def test_regressor_reproduces_skeleton(raw):
    reg, v = raw["J_regressor"], raw["v_template"]
    assert (reg >= 0).all()
    np.testing.assert_allclose(reg.sum(1), 1.0, atol=1e-12)
    err = np.linalg.norm(reg @ v - build_design().joints, axis=1)
    assert err.max() < 6e-6  # measured 4.2e-6 m


def test_skinning_weights(raw, mesh):
    w = raw["weights"]
    assert (w >= 0).all() and ((w > 0).sum(1) <= 4).all()
    np.testing.assert_allclose(w.sum(1), 1.0, atol=1e-12)
    assert (w.max(0) > 0.5).sum() >= 50  # nearly every joint drives some vertices
    e = mesh.edges_unique
    jump = np.abs(w[e[:, 0]] - w[e[:, 1]]).sum(1)
    # smooth across joints: blends span several edges (finger edges are ~ the 8 mm fade length)
    # measured: median 0.042, 90 % 0.275, 99 % 0.838
    assert np.median(jump) < 0.06 and np.quantile(jump, 0.9) < 0.4 and np.quantile(jump, 0.99) < 1.0
    parts = raw["face_parts"]
    assert parts.min() >= 0 and parts.max() < 55
    left_hand = np.isin(parts, [J["left_wrist"], *range(25, 40)])
    assert (mesh.triangles_center[left_hand][:, 0] > 0.6).all()


def test_landmarks_on_the_head(raw, mesh):
    parts = raw["face_parts"]
    assert np.isin(parts[raw["lmk_faces_idx"]], HEAD_PARTS).all()
    tri = mesh.vertices[mesh.faces[raw["lmk_faces_idx"]]]
    pts = np.einsum("nk,nkd->nd", raw["lmk_bary_coords"], tri)
    np.testing.assert_allclose(raw["lmk_bary_coords"].sum(1), 1.0)
    assert (pts[:, 1] > build_design().joint("neck")[1]).all() and (pts[:, 2] > 0.05).all()
    # brows above eyes above nose base above mouth; right side (OpenPose 17..21) at −x
    assert pts[0:10, 1].min() > pts[19:31, 1].max() > pts[14:19, 1].max() > pts[31:, 1].max()
    assert (pts[0:5, 0] < 0).all() and (pts[5:10, 0] > 0).all()


def test_contour_moves_with_yaw(raw, mesh):
    tri = mesh.vertices[mesh.faces[raw["dynamic_lmk_faces_idx"]]]
    pts = np.einsum("rkc,rkcd->rkd", raw["dynamic_lmk_bary_coords"], tri)  # (79, 17, 3)
    jaw_line_parts = [*HEAD_PARTS, J["neck"]]  # the jaw line borders the neck
    assert np.isin(raw["face_parts"][raw["dynamic_lmk_faces_idx"]], jaw_line_parts).all()
    assert pts[0, 8, 1] < pts[0, 0, 1]  # chin below the ear-level end
    assert pts[0, 0, 0] < 0 < pts[0, 16, 0]  # point 0 on the subject's right
    moved = np.linalg.norm(pts[39] - pts[0], axis=1)
    assert np.median(moved) > 0.017  # measured 25 mm
    assert len({tuple(r) for r in raw["dynamic_lmk_faces_idx"][:40]}) > 16  # measured 24
    mirror = np.linalg.norm(pts[39, :, 0] + pts[78, ::-1, 0])  # ±39° rows are mirror images
    assert mirror < 0.043  # measured 0.029 m over the 17 points


def test_hand_pca(raw):
    for side in "lr":
        c = raw[f"hands_components{side}"]
        np.testing.assert_allclose(c @ c.T, np.eye(45), atol=1e-10)
        assert raw[f"hands_mean{side}"].shape == (45,)
    # first component is a curl: the left-hand knuckle joints flex about −z (towards the palm)
    c0 = raw["hands_componentsl"][0].reshape(15, 3)
    assert abs(c0[:12, 2].sum()) > 0.6 * np.abs(c0[:12]).sum()  # measured 0.91
    mirror = np.tile([1.0, -1.0, -1.0], 15)
    np.testing.assert_allclose(raw["hands_componentsr"], raw["hands_componentsl"] * mirror)


def test_shape_and_expression_directions(raw, cache):
    b = raw["shapedirs"][:, :, :10].reshape(-1, 10)
    g = b.T @ b
    np.testing.assert_allclose(g - np.diag(np.diag(g)), 0.0, atol=1e-9 * g.max())
    assert np.all(np.diff(np.diag(g)) <= 0)  # ordered by variance
    model = jsmplx.load_model(synthetic.model_path(), dtype=jnp.float64)
    tall = synthetic.trait_betas(stature=1.0)
    v0 = jsmplx.forward(model, jsmplx.SMPLXParams()).vertices
    v1 = jsmplx.forward(model, jsmplx.SMPLXParams(betas=jnp.asarray(tall))).vertices
    dh = np.ptp(np.asarray(v1)[:, 1]) - np.ptp(np.asarray(v0)[:, 1])
    assert abs(dh - 0.07) < 0.002  # one standard deviation of stature, 7 cm: measured 70.05 mm
    e = raw["shapedirs"][:, :, 10:]
    labels = raw["weights"].argmax(1)
    off_face = ~np.isin(labels, HEAD_PARTS)
    assert np.abs(e[off_face]).max() == 0.0
    # every expression moves the face: the least one by 2.5 mm (measured)
    assert (np.abs(e).max(axis=(0, 1)) > 1.6e-3).all()
    ge = e.reshape(-1, 10).T @ e.reshape(-1, 10)
    np.testing.assert_allclose(ge - np.diag(np.diag(ge)), 0.0, atol=1e-9 * ge.max())


def test_vertex_joints_at_extremities(raw):
    v, ids = raw["v_template"], raw["vertex_joint_ids"]
    d = build_design()
    p = v[ids]
    head = np.isin(raw["weights"].argmax(1), HEAD_PARTS)
    assert p[0, 2] >= v[head, 2].max() - 1e-9  # nose tip is the most forward head point
    for k, eye in ((1, "right_eye"), (2, "left_eye")):
        assert np.linalg.norm(p[k] - d.joint(eye)) < 0.02
    assert p[3, 0] < -0.07 and p[4, 0] > 0.07  # ears
    for base, side in ((5, "left"), (8, "right")):
        ankle = d.joint(f"{side}_ankle")
        assert p[base, 2] > ankle[2] + 0.12 and p[base + 1, 2] > ankle[2] + 0.08  # toes
        assert p[base + 2, 2] < ankle[2] - 0.03 and p[base + 2, 1] < ankle[1]  # heel
        assert abs(p[base, 0]) < abs(p[base + 1, 0])  # big toe medial to the small toe
    left_tips, right_tips = p[11:16], p[16:21]
    assert (left_tips[1:, 0] > d.joint("left_index3")[0]).all()
    assert (right_tips[1:, 0] < d.joint("right_index3")[0]).all()
    for tip, name in zip(left_tips, ("thumb", "index", "middle", "ring", "pinky"), strict=True):
        assert np.linalg.norm(tip - d.points[f"left_{name}_tip"]) < 0.012


#: Arrays of the generated body that depend on the decimated mesh (vertex order and placement).
_MESH_KEYS = (
    "v_template", "f", "shapedirs", "J_regressor", "weights", "lmk_faces_idx",
    "dynamic_lmk_faces_idx", "vertex_joint_ids", "face_parts", "shape_trait_to_betas",
)  # fmt: skip
#: Arrays that come from an eigendecomposition (LAPACK), equal up to the CPU kernels' round-off.
_LAPACK_KEYS = ("hands_componentsl", "hands_componentsr")


def _surface_distance(points: np.ndarray, mesh: trimesh.Trimesh, k: int = 12) -> np.ndarray:
    """Exact distance of each point to ``mesh``: point-to-triangle over the k triangles with
    the nearest centroids (enough on a mesh of even triangles)."""
    tri = mesh.triangles
    _, cand = cKDTree(tri.mean(1)).query(points, k=k)
    pts = np.repeat(points, k, axis=0)
    cp = trimesh.triangles.closest_point(tri[cand.ravel()], pts)
    return np.linalg.norm(cp - pts, axis=1).reshape(-1, k).min(1)


def _landmark_points(a: dict[str, np.ndarray]) -> np.ndarray:
    v, f = a["v_template"], a["f"].astype(np.int64)
    st = np.einsum("lcd,lc->ld", v[f[a["lmk_faces_idx"].astype(np.int64)]], a["lmk_bary_coords"])
    dyn = v[f[a["dynamic_lmk_faces_idx"].astype(np.int64)]]  # (79, 17, 3 corners, 3)
    return np.concatenate([st, np.einsum("ajcd,ajc->ajd", dyn, a["dynamic_lmk_bary_coords"])
                           .reshape(-1, 3)])  # fmt: skip


def test_cache_file_holds_the_shipped_arrays_with_float32_pose_directions(cache, raw, tmp_path):
    # the cache stores what jsmplx/data ships, value for value; only the zero pose directions
    # are float32 (CACHE_FORMAT "2": half the bytes to inflate at every model load)
    with np.load(_build.SHIPPED_NEUTRAL, allow_pickle=False) as data:
        shipped = {k: data[k] for k in data.files}
    assert sorted(raw) == sorted([*shipped, "cache_format"])
    assert str(raw["cache_format"]) == _build.CACHE_FORMAT
    assert shipped["posedirs"].dtype == np.float64 and raw["posedirs"].dtype == np.float32
    for key in shipped:
        np.testing.assert_array_equal(raw[key], shipped[key], err_msg=key)
        if key != "posedirs":
            assert raw[key].dtype == shipped[key].dtype, key
    m32 = jsmplx.load_model(synthetic.model_path(), dtype=jnp.float64)
    old = dict(raw)
    old.pop("cache_format")
    old["posedirs"] = shipped["posedirs"]
    _build._write_atomic(tmp_path / "SMPLX_NEUTRAL.npz", old)  # a cache file of format "1"
    assert not _build._current(tmp_path / "SMPLX_NEUTRAL.npz")  # rewritten when met
    m64 = jsmplx.load_model(tmp_path / "SMPLX_NEUTRAL.npz", dtype=jnp.float64)
    assert m64.posedirs_cm.dtype == m32.posedirs_cm.dtype == jnp.float64
    for a, b in zip(jax.tree_util.tree_leaves(m32), jax.tree_util.tree_leaves(m64), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_generation_is_deterministic_and_equals_the_shipped_body():
    # the cache's file comes from the shipped arrays (jsmplx/data), which must be what the
    # generator makes now. Where this CPU reproduces the shipped mesh bit for bit, every array
    # must be equal bit for bit. Where its floating point differs (numpy and OpenBLAS pick other
    # kernels per CPU: an AVX2-only AMD EPYC made a different decimation of the same surface),
    # generation must still be deterministic on this machine, and the body the same body:
    # bounds set near what was measured there (surface 3.0 mm, joints 1.2e-7 m, landmarks and
    # vertex joints exact, the contour landmarks 7e-8 m, skinning labels 99.7 % equal)
    assert _build._current(_build.SHIPPED_NEUTRAL, cache_format=None)
    with np.load(_build.SHIPPED_NEUTRAL, allow_pickle=False) as data:
        raw = {k: data[k] for k in data.files}
    again = _build.generate_arrays()
    assert sorted(again) == sorted(raw)
    np.testing.assert_array_equal(again["generation_stats"][2:], raw["generation_stats"][2:])
    exact = np.array_equal(again["v_template"], raw["v_template"])
    for key in raw:
        assert again[key].dtype == raw[key].dtype, key
        assert again[key].shape == raw[key].shape, key
        if key == "generation_stats":  # seconds the generation took, then mesh counts
            continue
        if exact or key not in _MESH_KEYS + _LAPACK_KEYS:
            np.testing.assert_array_equal(again[key], raw[key], err_msg=key)
    if exact:
        return
    twice = _build.generate_arrays()  # deterministic on this machine
    for key in raw:
        if key != "generation_stats":
            np.testing.assert_array_equal(twice[key], again[key], err_msg=key)
    for side in "lr":  # an eigenbasis from LAPACK: round-off of the CPU's kernels
        np.testing.assert_allclose(again[f"hands_components{side}"], raw[f"hands_components{side}"],
                                   rtol=0, atol=1e-12)  # fmt: skip
    meshes = [trimesh.Trimesh(a["v_template"], a["f"].astype(np.int64), process=False)
              for a in (again, raw)]  # fmt: skip
    for x, y in ((0, 1), (1, 0)):
        assert _surface_distance(meshes[x].vertices, meshes[y]).max() < 0.004
    assert abs(meshes[0].volume / meshes[1].volume - 1) < 3e-5  # measured 1.3e-5
    joints = [a["J_regressor"] @ a["v_template"] for a in (again, raw)]
    np.testing.assert_allclose(joints[0], joints[1], rtol=0, atol=1e-6)
    vj = [a["v_template"][a["vertex_joint_ids"]] for a in (again, raw)]
    np.testing.assert_allclose(vj[0], vj[1], rtol=0, atol=1e-9)
    np.testing.assert_allclose(_landmark_points(again), _landmark_points(raw), rtol=0, atol=1e-7)
    _, nn = cKDTree(raw["v_template"]).query(again["v_template"])
    assert np.mean(again["weights"].argmax(1) == raw["weights"][nn].argmax(1)) > 0.995
    assert np.abs(again["shapedirs"] - raw["shapedirs"][nn]).max() < 0.003
    np.testing.assert_allclose(again["shape_trait_to_betas"], raw["shape_trait_to_betas"],
                               rtol=0, atol=0.02)  # fmt: skip


def test_frames_reproject_exactly(cache, tmp_path):
    frames = synthetic.make_frames(2, seed=3, persons=2, image_size=(320, 240))
    root = synthetic.write_frames(frames, tmp_path)
    from jsmplx import openpose
    from jsmplx.synthetic._frames import project

    for fr in frames:
        assert (root / "images" / f"{fr.name}.png").is_file()
        data = json.loads((root / "keypoints" / f"{fr.name}_keypoints.json").read_text())
        gt = dict(np.load(root / "ground_truth" / f"{fr.name}.npz"))
        assert len(data["people"]) == 2 and gt["joints"].shape == (2, 144, 3)
        f, c = float(gt["focal_length"]), gt["camera_center"]
        m = openpose.model_joint_map("smplx", use_face_contour=True)
        for p, person in enumerate(data["people"]):
            kp = {k: np.array(person[k]).reshape(-1, 3) for k in (
                "pose_keypoints_2d", "hand_left_keypoints_2d", "hand_right_keypoints_2d",
                "face_keypoints_2d")}  # fmt: skip
            assert kp["face_keypoints_2d"].shape == (70, 3)
            xy = project(gt["joints"][p][m], f, c)
            want = {
                "pose_keypoints_2d": xy[:25], "hand_left_keypoints_2d": xy[25:46],
                "hand_right_keypoints_2d": xy[46:67],
                "face_keypoints_2d": np.concatenate([xy[118:135], xy[67:118]]),
            }  # fmt: skip
            for k, w in want.items():
                got = kp[k][: len(w)]
                vis = got[:, 2] > 0
                assert vis.mean() > 0.9
                np.testing.assert_array_equal(got[vis, :2], w[vis])
    img = frames[0].image
    assert img.shape == (240, 320, 3) and img.std() > 26  # a rendered scene: measured 39.8


def test_frames_noise_drop_occlusion(cache):
    frames = synthetic.make_frames(
        3,
        seed=5,
        noise_px=2.0,
        confidence=(0.3, 0.9),
        drop_prob=0.2,
        occlusion_prob=1.0,
        render=False,
        image_size=(256, 256),
    )
    for fr in frames:
        kp = np.array(fr.keypoints["people"][0]["pose_keypoints_2d"]).reshape(-1, 3)
        conf = kp[:, 2]
        assert ((conf == 0) | ((conf >= 0.3) & (conf <= 0.9))).all()
        assert (kp[conf == 0, :2] == 0).all()
    allc = np.concatenate(
        [np.array(fr.keypoints["people"][0]["hand_left_keypoints_2d"])[2::3] for fr in frames]
    )
    assert 0.095 < (allc == 0).mean() < 0.21  # dropped or occluded: measured 14.3 %


@pytest.fixture(scope="session")
def gendered(cache) -> dict[str, dict[str, np.ndarray]]:
    out = {}
    for g in ("male", "female"):
        with np.load(synthetic.model_path(gender=g), allow_pickle=False) as data:
            out[g] = {k: data[k] for k in data.files}
    return out


def _measure(model_file: pathlib.Path) -> dict[str, float]:
    model = jsmplx.load_model(model_file, dtype=jnp.float64)
    out = jsmplx.forward(model, jsmplx.SMPLXParams())
    v, j = np.asarray(out.vertices), np.asarray(out.joints)
    return {
        "height": float(np.ptp(v[:, 1])),
        "shoulders": float(np.linalg.norm(j[J["left_shoulder"]] - j[J["right_shoulder"]])),
        "hips": float(np.linalg.norm(j[J["left_hip"]] - j[J["right_hip"]])),
        "arm": float(np.linalg.norm(j[J["left_wrist"]] - j[J["left_shoulder"]])),
        "chest_depth": float(np.ptp(v[np.abs(v[:, 1] - j[J["spine3"], 1]) < 0.02, 2])),
    }


def test_gendered_bodies_share_topology_and_differ_in_shape(cache, raw, gendered):
    """SMPLX_MALE / SMPLX_FEMALE: the neutral mesh carried to the gendered designs."""
    for g, arr in gendered.items():
        np.testing.assert_array_equal(arr["f"], raw["f"])
        np.testing.assert_array_equal(arr["weights"], raw["weights"])
        np.testing.assert_array_equal(arr["vertex_joint_ids"], raw["vertex_joint_ids"])
        assert arr["shapedirs"].shape == raw["shapedirs"].shape
        assert str(arr["generator_version"]) != str(raw["generator_version"])  # own version
        # shape directions of their own (not the neutral ones), still orthogonal
        b = arr["shapedirs"][:, :, :10].reshape(-1, 10)
        gram = b.T @ b
        assert np.abs(gram - np.diag(np.diag(gram))).max() < 1e-9 * np.diag(gram).max()
        assert not np.allclose(b, raw["shapedirs"][:, :, :10].reshape(-1, 10), atol=1e-4)
        # the regressor reproduces the gendered skeleton (refitted, not the neutral one)
        d = build_design(synthetic.GENDER_SPECS[g])
        err = np.abs(arr["J_regressor"] @ arr["v_template"] - d.joints).max()
        assert err < 1e-4
        mesh = trimesh.Trimesh(arr["v_template"], arr["f"].astype(np.int64), process=False)
        assert mesh.is_watertight and mesh.volume > 0.04
        for layout in ("smplh", "smpl"):  # all three layouts, in the folders of the neutral
            p = synthetic.model_path(layout, g)
            assert p.parent == synthetic.model_path(layout).parent
            assert p.name == f"{layout.upper()}_{g.upper()}.npz"
    m = _measure(synthetic.model_path(gender="male"))
    f = _measure(synthetic.model_path(gender="female"))
    n = _measure(synthetic.model_path())
    assert m["height"] > n["height"] + 0.06 > f["height"] + 0.12  # 1.79 / 1.70 / 1.62 m
    assert m["shoulders"] / m["hips"] > n["shoulders"] / n["hips"] > f["shoulders"] / f["hips"]
    assert m["arm"] > n["arm"] > f["arm"]
    assert f["chest_depth"] / f["height"] > n["chest_depth"] / n["height"]


def test_fit_default_model_folder_finds_gendered_files(cache):
    """``jsmplx fit`` without --model-folder loads SMPLX_<GENDER> of the procedural bodies."""
    from jsmplx._config import FitConfig
    from jsmplx._engine import _model_path
    from jsmplx._pipeline import EngineOptions

    for g in ("neutral", "male", "female"):
        p = _model_path(EngineOptions(FitConfig(), g, None, None, 118, 1))
        model = jsmplx.load_model(p, gender=g)
        assert p.name == f"SMPLX_{g.upper()}.npz" and model.gender == g
