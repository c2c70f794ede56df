"""Body-model loading and the forward pass against the PyTorch golden data and numpy oracles."""

from __future__ import annotations

import io
import json
import pickle
import zipfile

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jsmplx
from jsmplx._rotations import rodrigues

PARAM_KEYS = [
    "betas", "expression", "global_orient", "body_pose", "left_hand_pose", "right_hand_pose",
    "jaw_pose", "leye_pose", "reye_pose", "transl",
]  # fmt: skip


@pytest.fixture(scope="module")
def meta(golden):
    return json.loads((golden / "smplx_cases.json").read_text())


@pytest.fixture(scope="module")
def cases(golden):
    return dict(np.load(golden / "smplx_cases.npz"))


def _meta_cases(folder):
    meta = json.loads((folder / "smplx_cases.json").read_text())
    return meta, dict(np.load(folder / "smplx_cases.npz"))


def _params(cases, name, rows=slice(None), dtype=jnp.float32):
    return jsmplx.SMPLXParams(
        **{k: jnp.asarray(cases[f"{name}/{k}"][rows], dtype) for k in PARAM_KEYS}
    )


@pytest.mark.parametrize("filename", ["model.npz", "model.pkl"])
@pytest.mark.parametrize("config", ["smplify", "full", "pca6_contour"])
def test_golden(golden_set, filename, config):
    meta, cases = _meta_cases(golden_set)
    cfg = meta["configs"][config]
    model = jsmplx.load_model(golden_set / filename, vertex_ids=meta["vertex_ids"], **cfg)
    out = jax.jit(jax.vmap(jsmplx.forward, in_axes=(None, 0)))(model, _params(cases, config))
    for key in ("vertices", "joints", "full_pose"):
        want = cases[f"{config}/{key}"]
        got = np.asarray(getattr(out, key))
        assert got.shape == want.shape, key
        assert np.abs(got - want).max() <= 1e-5, (key, np.abs(got - want).max())


def test_model_folder_and_pytree(golden, meta, tmp_path):
    (tmp_path / "SMPLX_MALE.npz").write_bytes((golden / "model.npz").read_bytes())
    model = jsmplx.load_model(tmp_path, gender="male", vertex_ids=meta["vertex_ids"])
    assert model.kind == "smplx" and model.gender == "male"
    assert model.num_output_joints == 127
    leaves = jax.tree_util.tree_leaves(model)
    assert all(isinstance(x, jax.Array) for x in leaves)
    with pytest.raises(AttributeError):
        model.num_betas = 3  # frozen
    with pytest.raises(jsmplx.ModelFileError, match="SMPLX_FEMALE"):
        jsmplx.load_model(tmp_path, gender="female")


# ---------------------------------------------------------------------------------------------
# Transformations: vmap, jit, grad, retracing


@pytest.fixture(scope="module")
def model64(golden, meta):
    cfg = meta["configs"]["pca6_contour"]
    return jsmplx.load_model(
        golden / "model.npz", vertex_ids=meta["vertex_ids"], dtype=jnp.float64, **cfg
    )


def test_vmap_equals_loop_and_jit_equals_eager(model64, cases):
    p = _params(cases, "pca6_contour", dtype=jnp.float64)
    batched = jax.vmap(jsmplx.forward, in_axes=(None, 0))(model64, p)
    for i in range(8):
        pi = jax.tree_util.tree_map(lambda x, i=i: x[i], p)
        eager = jsmplx.forward(model64, pi)
        jitted = jax.jit(jsmplx.forward)(model64, pi)
        np.testing.assert_allclose(batched.joints[i], eager.joints, atol=1e-12)
        np.testing.assert_allclose(jitted.vertices, eager.vertices, atol=1e-12)


@pytest.mark.parametrize("group", PARAM_KEYS)
def test_grad_matches_finite_differences(model64, cases, group):
    p = _params(cases, "pca6_contour", rows=0, dtype=jnp.float64)
    rng = np.random.default_rng(0)
    w_j = jnp.asarray(rng.normal(size=(144, 3)))
    w_v = jnp.asarray(rng.normal(size=model64.v_template.shape))

    def loss(x):
        q = eqx_replace(p, group, x)
        out = jsmplx.forward(model64, q)
        return jnp.sum(out.joints * w_j) + jnp.sum(out.vertices * w_v) * 1e-2

    x0 = getattr(p, group)
    g = jax.grad(loss)(x0)
    eps = 1e-6
    for k in range(min(x0.shape[0], 6)):
        e = jnp.zeros_like(x0).at[k].set(eps)
        fd = (loss(x0 + e) - loss(x0 - e)) / (2 * eps)
        assert abs(float(g[k]) - float(fd)) <= 1e-5 * max(1.0, abs(float(fd))), (group, k)


def eqx_replace(p, name, value):
    return eqx.tree_at(lambda t: getattr(t, name), p, value)


def test_model_array_gradients_match_finite_differences(model64, cases):
    """The blend product's own reverse rule (``_blend``) also gives the cotangents of the model's
    arrays: blend directions, template, skinning weights, against central differences."""
    p = _params(cases, "pca6_contour", rows=0, dtype=jnp.float64)
    rng = np.random.default_rng(1)
    w_v = jnp.asarray(rng.normal(size=model64.v_template.shape))
    w_j = jnp.asarray(rng.normal(size=(144, 3)))

    names = ("blend_cm", "v_template_cm", "lbs_weights")

    def loss(arrays):
        m = eqx.tree_at(lambda t: tuple(getattr(t, n) for n in names), model64, arrays)
        out = jsmplx.forward(m, p)
        return jnp.sum(out.vertices * w_v) + jnp.sum(out.joints * w_j)

    x0 = tuple(getattr(model64, n) for n in names)
    g = jax.jit(jax.grad(loss))(x0)
    loss = jax.jit(loss)
    eps = 1e-6
    for k, index in ((0, (3, 5)), (0, (40, 200)), (1, (1, 7)), (2, (9, 2))):
        e = [jnp.zeros_like(x) for x in x0]
        e[k] = e[k].at[index].set(eps)
        hi = tuple(x + d for x, d in zip(x0, e, strict=True))
        lo = tuple(x - d for x, d in zip(x0, e, strict=True))
        fd = float((loss(hi) - loss(lo)) / (2 * eps))
        got = float(g[k][index])
        assert abs(got - fd) <= 1e-6 * max(1.0, abs(fd)), (names[k], index, got, fd)


def test_batched_gradient_equals_per_body_gradient(model64, cases):
    """vmap of the reverse rule: the gradient of a sum over 8 bodies equals each body's own."""
    p = _params(cases, "pca6_contour", dtype=jnp.float64)

    def loss(q):
        out = jsmplx.forward(model64, q)
        return jnp.sum(out.vertices**2) + jnp.sum(jnp.sin(out.joints))

    batched = jax.jit(jax.grad(lambda q: jnp.sum(jax.vmap(loss)(q))))(p)
    grad_one = jax.jit(jax.grad(loss))
    for i in (0, 5):
        one = grad_one(jax.tree_util.tree_map(lambda x, i=i: x[i], p))
        leaves = zip(
            jax.tree_util.tree_leaves(batched), jax.tree_util.tree_leaves(one), strict=True
        )
        for a, b in leaves:
            np.testing.assert_allclose(a[i], b, rtol=1e-12, atol=1e-12)


def test_full_mesh_skinning_form_equals_the_subset_form():
    """``forward`` skins through ``_skin_blocks``, the fit's vertex subset through ``_skin_rows``
    (step 5 either way). Under ``jit`` and ``vmap`` in float32 the values must be bit for bit
    equal (so fits, which detect collisions on ``forward``'s mesh, do not move). The three
    cotangents and a forward-mode tangent must agree to round-off (float64)."""
    from jsmplx._forward import _skin_blocks, _skin_rows

    rng = np.random.default_rng(3)
    w = rng.dirichlet(np.ones(55), size=500)
    a = rng.normal(size=(4, 55, 3, 4))
    r = rng.normal(size=(4, 3, 500))
    f32 = [jnp.asarray(x, jnp.float32) for x in (w, a, r)]
    rows, blocks = (jax.jit(jax.vmap(f, in_axes=(None, 0, 0))) for f in (_skin_rows, _skin_blocks))
    np.testing.assert_array_equal(np.asarray(rows(*f32)), np.asarray(blocks(*f32)))
    w64, a64, r64 = (jnp.asarray(x, jnp.float64) for x in (w, a, r))
    ct = jnp.asarray(rng.normal(size=(4, 3, 500)))
    for f in (_skin_rows, _skin_blocks):
        assert f(w64, a64[0], r64[0]).dtype == jnp.float64

    def cotangents(f):
        loss = lambda *x: jnp.sum(jax.vmap(f, (None, 0, 0))(*x) * ct)  # noqa: E731
        return jax.grad(loss, argnums=(0, 1, 2))(w64, a64, r64)

    grads = [cotangents(f) for f in (_skin_rows, _skin_blocks)]
    for g_rows, g_blocks in zip(*grads, strict=True):
        np.testing.assert_allclose(g_blocks, g_rows, rtol=1e-12, atol=1e-12)
    tan = [jax.jvp(f, (w64, a64[1], r64[1]), (w64 * 0.5, a64[2], r64[2]))[1]
           for f in (_skin_rows, _skin_blocks)]  # fmt: skip
    np.testing.assert_allclose(tan[1], tan[0], rtol=1e-12, atol=1e-12)


def test_stored_layouts_are_the_file_arrays(golden, meta):
    """``posedirs`` (a view of the coordinate-major ``blend_cm``), ``shapedirs_cm`` and the
    precomputed rest-joint regression equal the file's arrays in the file's order."""
    raw = {k: np.asarray(v, np.float64) for k, v in np.load(golden / "model.npz").items()}
    m = jsmplx.load_model(golden / "model.npz", vertex_ids=meta["vertex_ids"], dtype=jnp.float64)
    nv = raw["v_template"].shape[0]
    np.testing.assert_array_equal(m.posedirs, raw["posedirs"].reshape(nv * 3, -1).T)
    sd = np.asarray(m.shapedirs_cm).reshape(-1, 3, nv).transpose(2, 1, 0)
    np.testing.assert_array_equal(sd, np.asarray(m.shapedirs))
    np.testing.assert_array_equal(m.v_template_cm, raw["v_template"].T)
    np.testing.assert_allclose(m.j_template, raw["J_regressor"] @ raw["v_template"], atol=1e-12)
    np.testing.assert_allclose(
        m.j_shapedirs, np.einsum("jv,vks->jks", raw["J_regressor"], m.shapedirs), atol=1e-12
    )


def test_forward_mode_equals_reverse_mode(model64, cases):
    """The blend primitive's jvp and transpose rules agree: jacfwd = jacrev (joints w.r.t. body
    pose and betas), and a jvp w.r.t. the blend directions equals a central difference."""
    p = _params(cases, "pca6_contour", rows=4, dtype=jnp.float64)

    def joints(pose, betas):
        q = eqx.tree_at(lambda t: (t.body_pose, t.betas), p, (pose, betas))
        return jsmplx.forward(model64, q).joints

    fwd = jax.jit(jax.jacfwd(joints, argnums=(0, 1)))(p.body_pose, p.betas)
    rev = jax.jit(jax.jacrev(joints, argnums=(0, 1)))(p.body_pose, p.betas)
    for a, b in zip(fwd, rev, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-12)

    def verts(dirs):
        return jsmplx.forward(eqx.tree_at(lambda m: m.blend_cm, model64, dirs), p).vertices

    d0 = model64.blend_cm
    e = jnp.asarray(np.random.default_rng(2).normal(size=d0.shape))
    _, tangent = jax.jvp(verts, (d0,), (e,))
    fd = (verts(d0 + 1e-6 * e) - verts(d0 - 1e-6 * e)) / 2e-6
    np.testing.assert_allclose(tangent, fd, atol=1e-8)


def test_rodrigues_gradient_finite_at_zero():
    z = jnp.zeros(3, jnp.float64)
    jac = jax.jacobian(rodrigues)(z)
    assert np.all(np.isfinite(jac))
    # dR/dr at 0 is the generator of the cross product: d(R)/d(r_k) = [e_k]_x
    for k in range(3):
        ek = np.eye(3)[k]
        cross_k = np.stack([np.cross(ek, col) for col in np.eye(3)], axis=1)  # [e_k]_x
        np.testing.assert_allclose(jac[:, :, k], cross_k, atol=1e-12)
    # near zero the Taylor branch and the closed form agree with finite differences
    r = jnp.array([1e-5, -2e-5, 3e-5])
    np.testing.assert_allclose(rodrigues(r) @ rodrigues(-r), np.eye(3), atol=1e-12)


def test_forward_grad_finite_at_rest(model64):
    def loss(pose):
        return jnp.sum(jsmplx.forward(model64, jsmplx.SMPLXParams(body_pose=pose)).joints ** 2)

    g = jax.grad(loss)(jnp.zeros(63))
    assert np.all(np.isfinite(g)) and np.abs(g).max() > 0


def test_no_retrace_on_second_call(model64, cases):
    traces = []

    def f(model, params):
        traces.append(1)
        return jsmplx.forward(model, params)

    jf = jax.jit(f)
    p = _params(cases, "pca6_contour", rows=0, dtype=jnp.float64)
    jf(model64, p)
    p2 = jax.tree_util.tree_map(lambda x: x + 0.01, p)
    jf(model64, p2)
    assert len(traces) == 1


def test_rodrigues_matches_closed_form():
    rng = np.random.default_rng(1)
    for _ in range(20):
        r = rng.normal(size=3) * rng.uniform(0, 3)
        th = np.linalg.norm(r)
        k = r / th
        kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
        want = np.eye(3) + np.sin(th) * kx + (1 - np.cos(th)) * kx @ kx
        np.testing.assert_allclose(rodrigues(jnp.asarray(r)), want, atol=1e-12)


# ---------------------------------------------------------------------------------------------
# File layouts: v1.1 shapedirs, SMPL and SMPL+H through the same code, vertex ids in the file


def _numpy_lbs(raw, pose, betas, parents):
    """Independent float64 oracle: explicit per-joint loops of linear blend skinning."""
    nv = raw["v_template"].shape[0]
    nj = len(parents)
    sd = raw["shapedirs"][..., : betas.shape[0]]
    v = raw["v_template"] + sd @ betas
    jr = raw["J_regressor"] @ v
    rots = []
    for j in range(nj):
        r = pose[3 * j : 3 * j + 3]
        th = np.linalg.norm(r)
        if th < 1e-12:
            rots.append(np.eye(3))
            continue
        k = r / th
        kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
        rots.append(np.eye(3) + np.sin(th) * kx + (1 - np.cos(th)) * kx @ kx)
    feat = np.concatenate([(rots[j] - np.eye(3)).ravel() for j in range(1, nj)])
    v = v + (raw["posedirs"].reshape(nv * 3, -1) @ feat).reshape(nv, 3)
    g = [None] * nj
    for j in range(nj):
        local = np.eye(4)
        local[:3, :3] = rots[j]
        local[:3, 3] = jr[j] - (jr[parents[j]] if j else 0)
        g[j] = local if j == 0 else g[parents[j]] @ local
    joints = np.array([g[j][:3, 3] for j in range(nj)])
    a = []
    for j in range(nj):
        m = g[j].copy()
        m[:3, 3] -= m[:3, :3] @ jr[j]
        a.append(m)
    a = np.array(a)
    t = np.einsum("vj,jab->vab", raw["weights"], a)
    verts = np.einsum("vab,vb->va", t[:, :3, :3], v) + t[:, :3, 3]
    return verts, joints


def _small_layout(kind, seed=0, nv=300):
    rng = np.random.default_rng(seed)
    nj = {"smpl": 24, "smplh": 52}[kind]
    if kind == "smpl":
        parents = [-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 20, 21]
    else:
        par = list(jsmplx._model.SMPLX_PARENTS)
        keep = list(range(22)) + list(range(25, 55))
        remap = {old: new for new, old in enumerate(keep)}
        parents = [-1] + [remap[par[j]] for j in keep[1:]]
    w = rng.uniform(size=(nv, nj)) ** 4
    raw = {
        "v_template": rng.normal(size=(nv, 3)) * 0.3,
        "f": rng.integers(0, nv, size=(500, 3)).astype(np.uint32),
        "shapedirs": rng.normal(size=(nv, 3, 10)) * 0.01,
        "posedirs": rng.normal(size=(nv, 3, 9 * (nj - 1))) * 0.001,
        "J_regressor": rng.dirichlet(np.ones(nv), size=nj),
        "weights": w / w.sum(1, keepdims=True),
        "kintree_table": np.stack([np.array(parents, np.int64) % 4294967296, np.arange(nj)]),
    }
    if kind == "smplh":
        for s in "lr":
            raw[f"hands_components{s}"] = np.linalg.qr(rng.normal(size=(45, 45)))[0]
            raw[f"hands_mean{s}"] = rng.normal(size=45) * 0.1
    raw["vertex_joint_ids"] = np.arange(21) * 7
    return raw, parents


@pytest.mark.parametrize("kind", ["smpl", "smplh"])
def test_smpl_and_smplh_layouts_against_numpy_oracle(tmp_path, kind):
    raw, parents = _small_layout(kind)
    path = tmp_path / f"{kind.upper()}_NEUTRAL.npz"
    np.savez(path, **raw)
    model = jsmplx.load_model(path, use_pca=False, flat_hand_mean=True, dtype=jnp.float64)
    assert model.kind == kind and model.num_joints == len(parents)
    rng = np.random.default_rng(3)
    nbody = 23 if kind == "smpl" else 21
    params = dict(
        betas=rng.normal(size=10),
        global_orient=rng.normal(size=3) * 0.5,
        body_pose=rng.normal(size=3 * nbody) * 0.4,
        transl=rng.normal(size=3),
    )
    if kind == "smplh":
        params["left_hand_pose"] = rng.normal(size=45) * 0.3
        params["right_hand_pose"] = rng.normal(size=45) * 0.3
    p = jsmplx.SMPLXParams(**{k: jnp.asarray(v) for k, v in params.items()})
    out = jsmplx.forward(model, p)
    pose = np.concatenate(
        [params["global_orient"], params["body_pose"]]
        + ([params["left_hand_pose"], params["right_hand_pose"]] if kind == "smplh" else [])
    )
    verts, joints = _numpy_lbs(raw, pose, params["betas"], parents)
    np.testing.assert_allclose(out.vertices, verts + params["transl"], atol=1e-10)
    np.testing.assert_allclose(out.joints[: len(parents)], joints + params["transl"], atol=1e-10)
    np.testing.assert_allclose(
        out.joints[len(parents) :], verts[raw["vertex_joint_ids"]] + params["transl"], atol=1e-10
    )
    assert out.joints.shape[0] == model.num_output_joints == len(parents) + 21


def test_v11_shapedirs_layout(golden, meta, tmp_path):
    raw = dict(np.load(golden / "model.npz"))
    sd = raw["shapedirs"]
    big = np.zeros(sd.shape[:2] + (400,), sd.dtype)
    big[..., :10] = sd[..., :10]
    big[..., 300:310] = sd[..., 10:20]
    raw["shapedirs"] = big
    np.savez(tmp_path / "v11.npz", **raw)
    a = jsmplx.load_model(golden / "model.npz", vertex_ids=meta["vertex_ids"])
    b = jsmplx.load_model(tmp_path / "v11.npz", vertex_ids=meta["vertex_ids"])
    np.testing.assert_array_equal(a.shapedirs, b.shapedirs)
    c = jsmplx.load_model(tmp_path / "v11.npz", vertex_ids=meta["vertex_ids"], num_betas=300)
    assert c.num_betas == 300 and c.shapedirs.shape[-1] == 310


def test_vertex_ids_from_file(golden, meta, tmp_path):
    raw = dict(np.load(golden / "model.npz"))
    ids = np.array([meta["vertex_ids"][n] for n in jsmplx.VERTEX_JOINT_NAMES])
    raw["vertex_joint_ids"] = ids
    np.savez(tmp_path / "m.npz", **raw)
    m = jsmplx.load_model(tmp_path / "m.npz")
    np.testing.assert_array_equal(m.vertex_joint_ids, ids)
    # the official ids do not fit a 2,000-vertex body: a clear error, not a silent clip
    with pytest.raises(jsmplx.ModelFileError, match="vertex joint ids out of range"):
        jsmplx.load_model(golden / "model.npz")


# ---------------------------------------------------------------------------------------------
# Bad files


def test_truncated_npz(golden, tmp_path):
    data = (golden / "model.npz").read_bytes()
    bad = tmp_path / "trunc.npz"
    bad.write_bytes(data[: len(data) // 3])
    with pytest.raises(jsmplx.ModelFileError, match="trunc.npz: cannot read"):
        jsmplx.load_model(bad)


def test_missing_key_and_wrong_shape(golden, meta, tmp_path):
    raw = dict(np.load(golden / "model.npz"))
    del raw["posedirs"]
    np.savez(tmp_path / "nokey.npz", **raw)
    with pytest.raises(jsmplx.ModelFileError, match=r"nokey.npz: missing key 'posedirs'"):
        jsmplx.load_model(tmp_path / "nokey.npz", vertex_ids=meta["vertex_ids"])
    raw = dict(np.load(golden / "model.npz"))
    raw["weights"] = raw["weights"][:, :50]
    np.savez(tmp_path / "shape.npz", **raw)
    msg = r"key 'weights' has shape \(128, 50\), expected \(128, 55\)"
    with pytest.raises(jsmplx.ModelFileError, match=msg):
        jsmplx.load_model(tmp_path / "shape.npz", vertex_ids=meta["vertex_ids"])
    raw = dict(np.load(golden / "model.npz"))
    raw["kintree_table"] = raw["kintree_table"][:, :30]
    np.savez(tmp_path / "layout.npz", **raw)
    with pytest.raises(jsmplx.ModelFileError, match="30 joints"):
        jsmplx.load_model(tmp_path / "layout.npz")


def test_missing_file(tmp_path):
    with pytest.raises(jsmplx.ModelFileError, match="does not exist"):
        jsmplx.load_model(tmp_path / "nothing.npz")


class _Evil:
    def __reduce__(self):
        import os

        return (os.system, ("touch pwned",))


def test_malicious_pickle_refused(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    path = tmp_path / "evil.pkl"
    path.write_bytes(pickle.dumps({"v_template": _Evil()}, protocol=2))
    msg = r"evil.pkl: refuses to load global '(os|posix)\.system'"
    with pytest.raises(jsmplx.UnsafePickleError, match=msg):
        jsmplx.load_model(path)
    assert not (tmp_path / "pwned").exists()


def test_pickle_of_unknown_class_refused(tmp_path):
    buf = io.BytesIO()
    pickle.dump({"x": zipfile.ZipInfo("a")}, buf, protocol=2)
    path = tmp_path / "unknown.pkl"
    path.write_bytes(buf.getvalue())
    with pytest.raises(jsmplx.UnsafePickleError, match="zipfile.ZipInfo"):
        jsmplx.load_model(path)
