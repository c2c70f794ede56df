"""VPoser: torch-free checkpoint reading, golden agreement, safety, transforms, training."""

from __future__ import annotations

import importlib.abc
import io
import os
import pickle
import struct
import sys
import zipfile

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jsmplx import vposer
from jsmplx._posegen import sample_body_poses
from jsmplx._rotations import rodrigues


class _NoTorch(importlib.abc.MetaPathFinder):
    """Makes ``import torch`` fail while installed, proving the reader never needs it."""

    def find_spec(self, name, path=None, target=None):  # noqa: ANN001, ANN201
        if name == "torch" or name.startswith("torch."):
            raise ImportError("torch is blocked in this test")
        return None


@pytest.fixture
def no_torch():
    finder = _NoTorch()
    saved = {k: v for k, v in sys.modules.items() if k == "torch" or k.startswith("torch.")}
    for k in saved:
        del sys.modules[k]
    sys.meta_path.insert(0, finder)
    try:
        yield
    finally:
        sys.meta_path.remove(finder)
        sys.modules.update(saved)


# ---------------------------------------------------------------------------------------------
# an explicit numpy evaluation of the network, written from REFERENCE §5 alone


def _np_sixd(x: np.ndarray) -> np.ndarray:
    m = x.reshape(*x.shape[:-1], 3, 2)
    a, b = m[..., 0], m[..., 1]
    b1 = a / np.linalg.norm(a, axis=-1, keepdims=True)
    c = b - np.sum(b1 * b, -1, keepdims=True) * b1
    b2 = c / np.linalg.norm(c, axis=-1, keepdims=True)
    return np.stack([b1, b2, np.cross(b1, b2)], axis=-1)


def _np_decode(p: vposer.VPoserParams, z: np.ndarray) -> np.ndarray:
    s = 0.2 if p.version == 1 else 0.01
    lk = lambda x: np.where(x > 0, x, s * x)
    lin = lambda layer, x: x @ np.asarray(layer.weight, np.float64).T + np.asarray(layer.bias)
    h = lk(lin(p.dec_fc1, z))
    h = lk(lin(p.dec_fc2, h))
    return _np_sixd(lin(p.dec_out, h).reshape(len(z), 21, 6))


# ---------------------------------------------------------------------------------------------
# golden


@pytest.mark.parametrize("dtype,tol", [(jnp.float64, 1e-5), (jnp.float32, 2e-5)])
@pytest.mark.parametrize("version,name", [(1, "vposer_v1.pt"), (2, "vposer_v2.ckpt")])
def test_golden_checkpoints_decode_and_encode(
    golden_set, no_torch, version, name, dtype, tol
) -> None:
    """Both checkpoints load with torch blocked; decode/encode match the PyTorch outputs.

    Evaluated in float64 the difference is the reference's own float32 rounding (≤ 1e-5);
    in float32 both roundings add up (README of the golden data: ≤ 2e-5).
    """
    params = vposer.load(golden_set / name, dtype=dtype)
    assert "torch" not in sys.modules
    assert params.version == version
    d = np.load(golden_set / "vposer_cases.npz")
    aa, rot = jax.vmap(vposer.decode, (None, 0))(params, jnp.asarray(d["z"], dtype))
    assert rot.shape == (16, 21, 3, 3) and aa.shape == (16, 21, 3)
    np.testing.assert_allclose(
        np.asarray(rot).reshape(16, 21, 9), d[f"v{version}_pose_body_matrot"], atol=tol, rtol=0
    )
    np.testing.assert_allclose(aa, d[f"v{version}_pose_body"], atol=tol, rtol=0)
    mean, std = jax.vmap(vposer.encode, (None, 0))(params, jnp.asarray(d["pose_in"], dtype))
    np.testing.assert_allclose(mean, d[f"v{version}_enc_mean"], atol=tol, rtol=0)
    np.testing.assert_allclose(std, d[f"v{version}_enc_std"], atol=tol, rtol=0)
    # the explicit numpy network agrees too
    np.testing.assert_allclose(_np_decode(params, d["z"].astype(np.float64)), rot, atol=2e-5)


def test_folder_layouts(golden, tmp_path) -> None:
    for version, name, folder in [
        (1, "vposer_v1.pt", "vposer_v1_0"),
        (2, "vposer_v2.ckpt", "V02_05"),
    ]:
        snap = tmp_path / folder / "snapshots"
        snap.mkdir(parents=True)
        target = "TR00_E096.pt" if version == 1 else "V02_05_epoch=13_val_loss=0.03.ckpt"
        (snap / target).write_bytes((golden / name).read_bytes())
        p = vposer.load(tmp_path / folder)
        assert p.version == version
        q = vposer.load(snap)
        np.testing.assert_array_equal(p.dec_out.weight, q.dec_out.weight)


def test_npz_round_trip(golden, tmp_path) -> None:
    for name in ("vposer_v1.pt", "vposer_v2.ckpt"):
        p = vposer.load(golden / name)
        vposer.save(tmp_path / "w.npz", p)
        q = vposer.load(tmp_path / "w.npz")
        assert q.version == p.version
        for a, b in zip(jax.tree_util.tree_leaves(p), jax.tree_util.tree_leaves(q), strict=True):
            np.testing.assert_array_equal(a, b)


# ---------------------------------------------------------------------------------------------
# malicious pickles


class _Payload:
    def __init__(self, marker: str) -> None:
        self.marker = marker

    def __reduce__(self):  # noqa: ANN204
        return (os.system, (f"touch {self.marker}",))


def _zip_checkpoint(path, obj) -> None:  # noqa: ANN001
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr("evil/data.pkl", pickle.dumps(obj, protocol=2))
        zf.writestr("evil/version", "3\n")


def _legacy_checkpoint(path, obj) -> None:  # noqa: ANN001
    buf = io.BytesIO()
    for item in (0x1950A86A20F9469CFC6C, 1001, {"little_endian": True}, obj, []):
        pickle.dump(item, buf, protocol=2)
    path.write_bytes(buf.getvalue())


@pytest.mark.parametrize("writer", [_zip_checkpoint, _legacy_checkpoint])
def test_malicious_pickle_is_refused(tmp_path, writer) -> None:
    marker = tmp_path / "pwned"
    path = tmp_path / "vposer.ckpt"
    writer(path, {"state_dict": {"x": _Payload(str(marker))}})
    with pytest.raises(vposer.UnsafeCheckpointError) as err:
        vposer.load(path)
    msg = str(err.value)
    assert "vposer.ckpt" in msg and "system" in msg and "refuses to load global" in msg
    assert not marker.exists()


def test_non_whitelisted_builtin_is_refused(tmp_path) -> None:
    path = tmp_path / "bad.pt"
    _zip_checkpoint(path, {"state_dict": {"x": eval}})  # builtins.eval
    with pytest.raises(vposer.UnsafeCheckpointError, match=r"(__builtin__|builtins)\.eval'"):
        vposer.read_torch_checkpoint(path)


def _u(text: str) -> bytes:
    raw = text.encode()
    return b"X" + struct.pack("<I", len(raw)) + raw


def test_legacy_storage_layout_is_read(tmp_path) -> None:
    """A hand-assembled legacy file: a storage offset, non-contiguous strides, doubles."""
    data = np.arange(12, dtype=np.float64)
    obj = (
        b"\x80\x02}"
        + _u("t")
        + b"ctorch._utils\n_rebuild_tensor_v2\n("
        + b"("
        + _u("storage")
        + b"ctorch\nDoubleStorage\n"
        + _u("k0")
        + _u("cpu")
        + b"K\x0cNtQ"  # numel 12, no view; BINPERSID
        + b"K\x02"
        + b"K\x02K\x03\x86"
        + b"K\x01K\x04\x86"
        + b"\x89}tRs."
    )
    buf = io.BytesIO()
    for item in (0x1950A86A20F9469CFC6C, 1001, {"little_endian": True}):
        pickle.dump(item, buf, protocol=2)
    buf.write(obj)
    pickle.dump(["k0"], buf, protocol=2)
    buf.write(struct.pack("<q", 12) + data.tobytes())
    path = tmp_path / "t.pt"
    path.write_bytes(buf.getvalue())
    out = vposer.read_torch_checkpoint(path)
    expected = np.lib.stride_tricks.as_strided(data[2:], (2, 3), (8, 32))
    assert out["t"].dtype == np.float64
    np.testing.assert_array_equal(out["t"], expected)


# ---------------------------------------------------------------------------------------------
# network transforms


@pytest.fixture(scope="module")
def random_params() -> vposer.VPoserParams:
    return vposer.init(jax.random.PRNGKey(3), 2)


def test_vmap_jit_grad(random_params) -> None:
    p = random_params
    z = jax.random.normal(jax.random.PRNGKey(0), (5, 32))
    aa_b, rot_b = jax.vmap(vposer.decode, (None, 0))(p, z)
    aa_1, rot_1 = vposer.decode(p, z[2])
    np.testing.assert_allclose(rot_b[2], rot_1, atol=1e-6)
    np.testing.assert_allclose(aa_b[2], aa_1, atol=1e-6)
    aa_j, _ = jax.jit(vposer.decode)(p, z[2])
    np.testing.assert_allclose(aa_j, aa_1, atol=1e-6)
    m, s = vposer.encode(p, aa_1.reshape(63))
    assert m.shape == s.shape == (32,) and np.all(np.asarray(s) > 0)
    g = jax.grad(lambda zz: jnp.sum(vposer.decode(p, zz)[0] ** 2))(z[0])
    assert np.all(np.isfinite(np.asarray(g)))
    gp = jax.grad(lambda pp: jnp.sum(vposer.encode(pp, aa_1.reshape(63))[0]))(p)
    assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree_util.tree_leaves(gp))


@pytest.mark.parametrize("version", [1, 2])
def test_decoder_weights_give_the_same_function(version) -> None:
    """``decode(params, z, decoder_weights(params))`` (the fit's form, both weight layouts) is
    the plain decoder: the same values (and the numpy oracle's), gradients with respect to
    ``z`` and to every parameter equal to the plain decoder's and to central finite
    differences, and forward-over-reverse second derivatives (float64, under jit and vmap)."""
    p = vposer.init(jax.random.PRNGKey(7), version, hidden=128, dtype=jnp.float64)
    z = jax.random.normal(jax.random.PRNGKey(8), (3, 32), jnp.float64)
    w = vposer.decoder_weights(p)
    assert w.fc2.shape == p.dec_fc2.weight.shape[::-1]
    _, rot = jax.jit(jax.vmap(vposer.decode, (None, 0, None)))(p, z, w)
    np.testing.assert_allclose(rot, _np_decode(p, np.asarray(z)), atol=1e-12)

    def loss(pp, zz, dual):
        ww = vposer.decoder_weights(pp) if dual else None
        aa = jax.vmap(vposer.decode, (None, 0, None))(pp, zz, ww)[0]
        return jnp.sum(jnp.sin(aa) * jnp.arange(63.0).reshape(21, 3))

    leaves = lambda t: [np.asarray(x) for x in jax.tree_util.tree_leaves(t)]  # noqa: E731
    g_plain = jax.jit(jax.grad(loss, (0, 1)), static_argnums=2)(p, z, False)
    g_dual = jax.jit(jax.grad(loss, (0, 1)), static_argnums=2)(p, z, True)
    for a, b in zip(leaves(g_plain), leaves(g_dual), strict=True):
        np.testing.assert_allclose(b, a, rtol=1e-10, atol=1e-12 * (np.abs(a).max() + 1.0))
    # directional derivatives against central differences: in z, and in the decoder's
    # weights (there Richardson-extrapolated: the loss curves strongly along such a direction)
    rng = np.random.default_rng(0)
    dz = jnp.asarray(rng.normal(size=z.shape))
    eps = 1e-5
    jloss = jax.jit(loss, static_argnums=2)  # compiled once per layout, not run op by op
    fd_z = (jloss(p, z + eps * dz, True) - jloss(p, z - eps * dz, True)) / (2 * eps)
    # agreement is bounded by the differences' round-off, about 1e-16 · |loss| / h: 1e-10 to
    # 3e-9 of the derivatives here
    np.testing.assert_allclose(float(jnp.vdot(g_dual[1], dz)), float(fd_z), rtol=1e-8)
    dec = lambda q: (q.dec_fc1.weight, q.dec_fc2.weight, q.dec_out.weight, q.dec_out.bias)  # noqa: E731
    dp = tuple(jnp.asarray(rng.normal(size=x.shape)) for x in dec(p))
    shift = lambda s: eqx.tree_at(dec, p, tuple(x + s * d for x, d in zip(dec(p), dp, strict=True)))  # noqa: E731
    central = lambda h: (jloss(shift(h), z, True) - jloss(shift(-h), z, True)) / (2 * h)  # noqa: E731
    fd_p = (4 * central(1e-6) - central(2e-6)) / 3
    g_p = sum(float(jnp.vdot(a, d)) for a, d in zip(dec(g_dual[0]), dp, strict=True))
    np.testing.assert_allclose(g_p, float(fd_p), rtol=1e-8)
    # forward mode through the custom derivative (Hessian in z of one row)
    h_plain = jax.jit(jax.hessian(lambda zz: loss(p, zz, False)))(z[:1])
    h_dual = jax.jit(jax.hessian(lambda zz: loss(p, zz, True)))(z[:1])
    np.testing.assert_allclose(h_dual, h_plain, rtol=1e-9, atol=1e-12 * np.abs(h_plain).max())


def test_v1_init_has_no_extra_layer() -> None:
    p = vposer.init(jax.random.PRNGKey(0), 1)
    assert p.enc_fc3 is None and p.version == 1
    m, _ = vposer.encode(p, jnp.zeros(63))
    assert m.shape == (32,)


def test_decoded_rotations_are_proper(random_params) -> None:
    _, rot = vposer.decode(random_params, jax.random.normal(jax.random.PRNGKey(1), (32,)))
    np.testing.assert_allclose(
        rot @ jnp.swapaxes(rot, -1, -2), np.broadcast_to(np.eye(3), rot.shape), atol=1e-5
    )
    np.testing.assert_allclose(jnp.linalg.det(rot), 1.0, atol=1e-5)


# ---------------------------------------------------------------------------------------------
# the shipped demo prior and training


def test_demo_prior_round_trip() -> None:
    """decode → encode → decode on the shipped demo prior stays close."""
    p = vposer.load_demo()
    assert vposer.demo_path().stat().st_size < 8 * 2**20
    z = 0.5 * jax.random.normal(jax.random.PRNGKey(0), (64, 32))
    aa, rot = jax.vmap(vposer.decode, (None, 0))(p, z)
    mean, _ = jax.vmap(vposer.encode, (None, 0))(p, aa.reshape(64, 63))
    _, rot2 = jax.vmap(vposer.decode, (None, 0))(p, mean)
    # mean geodesic-ish error per joint: Frobenius distance, well below a 0.3 rad rotation
    err = np.linalg.norm(np.asarray(rot2 - rot), axis=(-2, -1))
    assert err.mean() < 0.1, err.mean()  # measured 0.067


def test_demo_prior_decodes_plausible_poses() -> None:
    """Samples z ~ N(0, I) respect the knee/elbow bending direction (angle-prior signs)."""
    p = vposer.load_demo()
    aa, _ = jax.vmap(vposer.decode, (None, 0))(
        p, jax.random.normal(jax.random.PRNGKey(4), (256, 32))
    )
    pose = np.asarray(aa).reshape(256, 63)
    wrong = pose[:, [52, 55, 9, 12]] * np.array([1, -1, -1, -1]) > 0.2
    assert wrong.mean() < 0.02  # measured 0.0137 (14 of 1024)


def test_training_lowers_validation_loss() -> None:
    data = sample_body_poses(2000, 0).astype(np.float32)
    cfg = vposer.TrainConfig(
        hidden=32, batch_size=256, learning_rates=(1e-3, 5e-4), epochs_per_lr=2, seed=0
    )
    res = vposer.train(data, cfg, progress=False)
    vals = [h["val_total"] for h in res.history]
    assert len(vals) == 4
    assert vals[-1] < 0.9 * vals[0]  # measured 0.645 (107.4 → 69.3)
    assert res.best_val_loss == min(vals)
    assert [h["lr"] for h in res.history] == pytest.approx([1e-3, 1e-3, 5e-4, 5e-4])
    # eval mode after training is consistent: the running statistics track the data
    # measured: 0.045 at most
    np.testing.assert_allclose(res.params.enc_bn1.running_mean, data.mean(0), atol=0.07)


def test_losses_are_zero_for_a_perfect_reconstruction(random_params) -> None:
    cfg = vposer.TrainConfig(c5=0.0)
    r = rodrigues(jnp.asarray(sample_body_poses(4, 1)).reshape(4, 21, 3))
    z = jnp.zeros((4, 32))
    terms = eqx.filter_jit(vposer._train._loss_terms)(r, r, z, z + 1, random_params, cfg)
    for k in ("kl", "rec", "ortho", "det", "l2", "total"):
        assert abs(float(terms[k])) < 1e-5, k


def test_cli_train(tmp_path) -> None:
    import argparse

    from jsmplx.vposer._cli import add_train_parser

    data = tmp_path / "amass"
    (data / "A" / "s1").mkdir(parents=True)
    (data / "B").mkdir()
    poses = np.zeros((600, 156), np.float32)
    poses[:, 3:66] = sample_body_poses(600, 2)
    np.savez(data / "A" / "s1" / "walk_poses.npz", poses=poses)
    np.savez(data / "B" / "run_poses.npz", poses=poses[:300])
    np.savez(data / "A" / "shape.npz", betas=np.zeros(16))
    parser = argparse.ArgumentParser()
    add_train_parser(parser.add_subparsers())
    out = tmp_path / "vp.npz"
    args = parser.parse_args(
        [
            "train",
            "--data",
            str(data),
            "--out",
            str(out),
            "--holdout",
            "B/*",
            "--epochs-per-lr",
            "1",
            "--lr",
            "1e-3",
            "--hidden",
            "16",
            "--batch-size",
            "256",
            "--no-progress",
        ]
    )
    assert args.func(args) == 0
    assert vposer.load(out).version == 2
    tr, held, tf, hf = vposer.load_amass_poses(data, holdout=["B/*"])
    assert tr.shape == (600, 63) and held.shape == (300, 63) and hf == ["B/run_poses.npz"]
