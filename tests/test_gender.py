"""Gender classifier (supplementary §9): network vs numpy and torch, reader, crops, training,
labelling a data folder, and a fit that uses the gendered model."""

from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jsmplx
from jsmplx import gender

DATA = pathlib.Path(__file__).parent / "data"
FIXTURE = DATA / "resnet18_w2.pth"  # made by benchmarks/make_gender_fixture.py with torch 2.13
REF = DATA / "resnet18_w2_ref.npz"


# ---------------------------------------------------------------------------------------------
# an explicit numpy ResNet-18


def _np_conv(x: np.ndarray, w: np.ndarray, stride: int, pad: int) -> np.ndarray:
    """NHWC convolution by the definition: a sum over kernel taps of shifted slices."""
    b, h, wd, _ = x.shape
    cout, cin, kh, kw = w.shape
    xp = np.pad(x, ((0, 0), (pad, pad), (pad, pad), (0, 0)))
    ho, wo = (h + 2 * pad - kh) // stride + 1, (wd + 2 * pad - kw) // stride + 1
    out = np.zeros((b, ho, wo, cout))
    for i in range(kh):
        for j in range(kw):
            patch = xp[:, i : i + stride * ho : stride, j : j + stride * wo : stride, :]
            out += patch @ w[:, :, i, j].T
    return out


def _np_bn(x: np.ndarray, sd: dict, p: str, train: bool = False) -> np.ndarray:
    if train:
        mean, var = x.mean((0, 1, 2)), x.var((0, 1, 2))
    else:
        mean, var = sd[f"{p}.running_mean"], sd[f"{p}.running_var"]
    return (x - mean) / np.sqrt(var + 1e-5) * sd[f"{p}.weight"] + sd[f"{p}.bias"]


def _np_maxpool(x: np.ndarray) -> np.ndarray:
    b, h, w, c = x.shape
    xp = np.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)), constant_values=-np.inf)
    ho, wo = (h - 1) // 2 + 1, (w - 1) // 2 + 1
    out = np.full((b, ho, wo, c), -np.inf)
    for i in range(3):
        for j in range(3):
            out = np.maximum(out, xp[:, i : i + 2 * ho : 2, j : j + 2 * wo : 2, :])
    return out


def _np_resnet(sd: dict, x: np.ndarray, train: bool = False) -> np.ndarray:
    relu = lambda a: np.maximum(a, 0.0)  # noqa: E731
    h = _np_maxpool(relu(_np_bn(_np_conv(x, sd["conv1.weight"], 2, 3), sd, "bn1", train)))
    for i in range(1, 5):
        for j in range(2):
            p = f"layer{i}.{j}"
            s = 2 if (i > 1 and j == 0) else 1
            y = relu(_np_bn(_np_conv(h, sd[f"{p}.conv1.weight"], s, 1), sd, f"{p}.bn1", train))
            y = _np_bn(_np_conv(y, sd[f"{p}.conv2.weight"], 1, 1), sd, f"{p}.bn2", train)
            if f"{p}.downsample.0.weight" in sd:
                h = _np_bn(_np_conv(h, sd[f"{p}.downsample.0.weight"], s, 0), sd,
                           f"{p}.downsample.1", train)  # fmt: skip
            h = relu(y + h)
    return h.mean((1, 2)) @ sd["fc.weight"].T + sd["fc.bias"]


@pytest.fixture(scope="module")
def fixture_sd() -> dict:
    raw = gender.read_torchvision_state_dict(FIXTURE)
    return {k: np.asarray(v, np.float64) for k, v in raw.items()}


@pytest.fixture(scope="module")
def ref() -> dict:
    with np.load(REF) as z:
        return {k: z[k] for k in z.files}


def test_torchvision_reader_reads_the_torch_file(fixture_sd) -> None:
    """The torch-written zip (torch.save of a resnet18-layout state dict, 1000-way fc)."""
    raw = gender.read_torchvision_state_dict(FIXTURE)
    assert "torch" not in sys.modules
    assert raw["layer3.0.downsample.0.weight"].shape == (8, 4, 1, 1)
    assert raw["bn1.num_batches_tracked"].dtype == np.int64
    assert int(raw["bn1.num_batches_tracked"]) == 7
    assert raw["fc.weight"].shape == (1000, 16) and raw["conv1.weight"].dtype == np.float32
    assert "layer1.0.downsample.0.weight" not in raw  # stage 1 keeps its shortcut
    params = gender.from_state_dict(raw)
    assert params.width == 2 and params.layers[1][0].down_conv is not None
    # a 2-way head replaces ImageNet's; load() refuses the 1000-way file with a clear error
    head = gender.load_imagenet(FIXTURE, jax.random.PRNGKey(3))
    assert head.fc.weight.shape == (2, 16)
    np.testing.assert_array_equal(np.asarray(head.conv1.weight), raw["conv1.weight"])
    with pytest.raises(ValueError, match=r"resnet18_w2.pth: head has 1000 outputs"):
        gender.load(FIXTURE)
    bad = dict(raw)
    bad.pop("layer2.1.bn2.running_var")
    with pytest.raises(ValueError, match=r"x.pth: not a ResNet-18 state dict \(no 'layer2.1.bn2"):
        gender.from_state_dict(bad, source="x.pth")


def test_network_matches_numpy_and_torch(fixture_sd, ref) -> None:
    """Eval and train mode against the explicit numpy pass and torch's own outputs."""
    params = gender.from_state_dict(fixture_sd, dtype=jnp.float64)
    x = ref["input_nhwc"].astype(np.float64)
    z = np.asarray(jax.jit(gender.logits)(params, jnp.asarray(x)))
    np.testing.assert_allclose(z, _np_resnet(fixture_sd, x), rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(z, ref["eval_logits"], rtol=1e-4, atol=1e-4)  # torch float32
    zt, upd = jax.jit(gender.logits_train)(params, jnp.asarray(x))
    np.testing.assert_allclose(np.asarray(zt), _np_resnet(fixture_sd, x, train=True), atol=1e-9)
    np.testing.assert_allclose(np.asarray(zt), ref["train_logits"], rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(np.asarray(upd.bn1.running_mean), ref["bn1_running_mean"],
                               rtol=1e-5, atol=1e-6)  # fmt: skip
    np.testing.assert_allclose(np.asarray(upd.bn1.running_var), ref["bn1_running_var"],
                               rtol=1e-5, atol=1e-6)  # fmt: skip
    p = np.asarray(jax.jit(gender.probabilities)(params, jnp.asarray(x)))
    np.testing.assert_allclose(p, np.exp(z) / np.exp(z).sum(1, keepdims=True), rtol=1e-12)


def test_jit_vmap_grad_and_round_trip(fixture_sd, tmp_path) -> None:
    params = gender.replace_head(gender.from_state_dict(fixture_sd, dtype=jnp.float64),
                                 jax.random.PRNGKey(1))  # fmt: skip
    x = jnp.asarray(np.random.default_rng(0).normal(size=(2, 32, 32, 3)))
    z = _np_resnet(gender.to_state_dict(params), np.asarray(x))
    np.testing.assert_allclose(jax.jit(gender.logits)(params, x), z, atol=1e-10)
    per = jax.jit(jax.vmap(lambda im: gender.logits(params, im[None])[0]))(x)
    np.testing.assert_allclose(per, z, atol=1e-10)
    # gradient of the §9.2 loss with respect to the head bias, against central differences
    y = jnp.array([0, 1])

    @jax.jit
    def loss(b: jnp.ndarray) -> jnp.ndarray:
        p = gender.ResNetParams(params.conv1, params.bn1, params.layers,
                                type(params.fc)(params.fc.weight, b))  # fmt: skip
        return gender.classifier_loss(p, x, y, 1e-3)[0]

    g = jax.jit(jax.grad(loss))(params.fc.bias)
    e = 1e-6
    fd = [(loss(params.fc.bias.at[k].add(e)) - loss(params.fc.bias.at[k].add(-e))) / (2 * e)
          for k in range(2)]  # fmt: skip
    np.testing.assert_allclose(g, fd, rtol=1e-6, atol=1e-9)
    path = tmp_path / "c.npz"
    gender.save(path, params, note="x")
    back = gender.load(path, dtype=jnp.float64)
    np.testing.assert_allclose(jax.jit(gender.logits)(back, x), z, rtol=1e-5, atol=1e-6)  # f32


# ---------------------------------------------------------------------------------------------
# crops (§9.1)


def _body(x0: float = 100.0, y0: float = 50.0, h: float = 300.0) -> np.ndarray:
    """A standing BODY_25 skeleton whose joints span ``h`` pixels from (x0, y0)."""
    rng = np.random.default_rng(0)
    kp = np.zeros((25, 3))
    kp[:, 0] = x0 + rng.uniform(0, 0.4 * h, 25)
    kp[:, 1] = y0 + rng.uniform(0, h, 25)
    kp[0, 1], kp[11, 1] = y0, y0 + h  # nose at the top, right ankle at the bottom
    kp[:, 2] = 0.8
    return kp


def test_crop_criteria() -> None:
    kp = _body()
    box = gender.crop_box(kp, margin=0.1)
    assert box.ok
    assert box.side == pytest.approx(300 * 1.2)
    cx = 0.5 * (kp[:, 0].min() + kp[:, 0].max())
    assert box.x0 + box.side / 2 == pytest.approx(cx) and box.y0 == pytest.approx(50 - 30)
    for part, ids in gender.PART_GROUPS.items():
        k = kp.copy()
        k[list(ids), 2] = 0.2  # below the confidence threshold
        b = gender.crop_box(k)
        assert not b.ok and b.reason == f"no confident {part} joint"
        k[ids[-1], 2] = 0.5  # one confident joint is enough
        assert gender.crop_box(k).ok
    small = gender.crop_box(_body(h=150.0), margin=0.15)  # 150·1.3 = 195 px < 200
    assert not small.ok and "smaller than 200 px" in small.reason
    assert gender.crop_box(_body(h=160.0), margin=0.15).ok  # 208 px
    kp_far = kp.copy()
    kp_far[5] = (2000.0, 2000.0, 0.1)  # an unconfident outlier does not grow the box
    assert gender.crop_box(kp_far, margin=0.1).side == pytest.approx(box.side)


def test_extract_crop_is_the_box() -> None:
    img = np.random.default_rng(1).integers(0, 255, (300, 260, 3), dtype=np.uint8)
    box = gender.CropBox(40.0, 100.0, 224.0)  # exactly 224 px: no resampling
    out = gender.extract_crop(img, box)
    assert out.shape == (224, 224, 3)
    np.testing.assert_array_equal(out[:200, :220], img[100:300, 40:260])
    assert not out[200:].any() and not out[:, 220:].any()  # outside the image: black


def test_gender_label_threshold() -> None:
    assert gender.gender_label([0.95, 0.05]) == ("male", 0.95)
    assert gender.gender_label([0.08, 0.92]) == ("female", 0.92)
    assert gender.gender_label([0.85, 0.15]) == ("neutral", 0.85)
    assert gender.gender_label([0.85, 0.15], threshold=0.8)[0] == "male"


# ---------------------------------------------------------------------------------------------
# training (§9.2)


def _toy(n: int, rng: np.random.Generator, side: int = 16) -> tuple[np.ndarray, np.ndarray]:
    """Separable toy crops: class 0 has a bright square in the middle, class 1 none."""
    y = np.arange(n) % 2
    x = rng.integers(0, 60, (n, side, side, 3)).astype(np.uint8)
    q = side // 4
    x[y == 0, q : 3 * q, q : 3 * q] = 230
    return x, y


def test_cli_train_on_a_crop_folder(tmp_path, capsys) -> None:
    """``jsmplx gender train`` on a crop folder: the head stages then the whole-network stage
    at the given rates; the held-out accuracy reaches 1 on separable crops; the whole-network
    stage moves the backbone away from its initialisation."""
    from PIL import Image

    from jsmplx._cli import main

    x, y = _toy(16, np.random.default_rng(2), side=208)
    for name in gender.CLASSES:
        (tmp_path / "d" / name).mkdir(parents=True)
    for i, (im, k) in enumerate(zip(x, y, strict=True)):
        Image.fromarray(im).save(tmp_path / "d" / gender.CLASSES[k] / f"{i}.png")
    Image.fromarray(np.zeros((150, 300, 3), np.uint8)).save(tmp_path / "d" / "male" / "tiny.png")
    out = tmp_path / "c.npz"
    code = main(["gender", "train", "--data", str(tmp_path / "d"), "--out", str(out),
                 "--width", "2", "--epochs-per-lr", "1", "--batch-size", "8",
                 "--val-fraction", "0.25", "--input-size", "16", "--head-lrs", "0.05", "0.01",
                 "--full-lrs", "0.001"])  # fmt: skip
    text = capsys.readouterr()
    assert code == 0 and out.is_file()
    assert "16 crops (8 male, 8 female), 1 skipped" in text.out
    assert "tiny.png: 300x150 is smaller than 200x200 px" in text.err
    epochs = [ln.split(":")[0] for ln in text.out.splitlines() if ln.startswith("epoch")]
    assert epochs == ["epoch 0 (head, lr 0.05)", "epoch 1 (head, lr 0.01)",
                      "epoch 2 (full, lr 0.001)"]  # fmt: skip
    assert "accuracy 1.000" in text.out
    assert gender.load(out).width == 2
    # the same crops in process (the compiled steps are re-used): the head stage alone keeps
    # the backbone as initialised, the whole-network stage moves it
    xs, ys, _ = gender.load_crop_folder(tmp_path / "d", size=16)
    init = gender.init(jax.random.PRNGKey(0), 2)
    w0 = np.asarray(init.layers[0][0].conv1.weight)
    for full, moved in (((), False), ((1e-3,), True)):
        cfg = gender.TrainConfig(width=2, epochs_per_lr=1, head_lrs=(5e-2,), full_lrs=full,
                                 batch_size=8, val_fraction=0.25)  # fmt: skip
        last = gender.train(xs, ys, cfg, init_params=init).last_params
        w = np.asarray(last.layers[0][0].conv1.weight)
        assert np.array_equal(w, w0) != moved
        assert not np.array_equal(np.asarray(last.fc.weight), np.asarray(init.fc.weight))


def test_scratch_stage_auxiliary_regression() -> None:
    """The scratch stage's objective is the §9.2 loss plus ``aux_weight`` × the mean squared
    error over the finite auxiliary targets (checked against ``classifier_loss`` with targets
    off the auxiliary head by a known amount); its learning rate follows the cosine decay."""
    from jsmplx.gender._train import _aux_loss

    x, y = _toy(4, np.random.default_rng(5))
    xs, ys = gender.preprocess(x), jnp.asarray(y, jnp.int32)
    params = gender.init(jax.random.PRNGKey(1), 2)
    head = gender.replace_head(params, jax.random.PRNGKey(2), num_classes=3).fc
    wd, aw = jnp.asarray(1e-3), jnp.asarray(0.7)
    ref = gender.classifier_loss(params, xs, ys, 1e-3)[0]
    with_aux = gender.ResNetParams(params.conv1, params.bn1, params.layers, head)
    t = np.asarray(gender.logits_train(with_aux, xs)[0]) + 0.5  # head(features) + 0.5
    t[0, 1] = t[2, 0] = np.nan  # unknown entries are left out of the mean
    got = _aux_loss((params, head), xs, ys, jnp.asarray(t), wd, aw)[0]
    np.testing.assert_allclose(got, ref + 0.7 * 0.25, rtol=1e-6)
    none = _aux_loss((params, head), xs, ys, jnp.full((4, 3), jnp.nan), wd, aw)[0]
    np.testing.assert_allclose(none, ref, rtol=1e-7)
    cfg = gender.TrainConfig(width=2, epochs_per_lr=1, head_lrs=(1e-2,), full_lrs=(),
                             scratch_epochs=2, scratch_lr=1e-2, batch_size=4,
                             val_fraction=0.25)  # fmt: skip
    x8, y8 = _toy(8, np.random.default_rng(6))
    aux = np.random.default_rng(7).normal(size=(8, 3))
    res = gender.train(x8, y8, cfg, init_params=params, aux_targets=aux)
    assert [(h["stage"], h["lr"]) for h in res.history] == [
        ("scratch", 1e-2), ("scratch", 5e-3), ("head", 1e-2)]  # cos(0), cos(π/2)  # fmt: skip
    moved = np.asarray(res.last_params.layers[0][0].conv1.weight)
    assert not np.array_equal(moved, np.asarray(params.layers[0][0].conv1.weight))


def test_heatmap_loss_against_a_loop() -> None:
    """``heatmap_loss`` against its definition computed cell by cell in numpy: a normalised
    Gaussian target per keypoint, the cross-entropy with the spatial softmax of its map, the
    mean over visible keypoints inside the input; invisible and outside keypoints are left
    out."""
    rng = np.random.default_rng(3)
    b, h, w, k, stride, sigma = 2, 5, 4, 3, 8.0, 1.3
    maps = rng.normal(size=(b, h, w, k))
    kp = np.concatenate([rng.uniform(0, [w * stride, h * stride], (b, k, 2)),
                         np.ones((b, k, 1))], -1)  # fmt: skip
    kp[0, 1, 2] = 0.0  # not visible
    kp[1, 2, 0] = w * stride + 3.0  # outside the input
    total, n = 0.0, 0
    for i in range(b):
        for j in range(k):
            x, y, v = kp[i, j]
            if v <= 0 or not (0 <= x < w * stride and 0 <= y < h * stride):
                continue
            t = np.zeros((h, w))
            for r in range(h):
                for c in range(w):
                    d2 = ((c + 0.5) * stride - x) ** 2 + ((r + 0.5) * stride - y) ** 2
                    t[r, c] = np.exp(-d2 / (2 * (sigma * stride) ** 2))
            t /= t.sum()
            z = maps[i, :, :, j]
            logp = z - np.log(np.exp(z - z.max()).sum()) - z.max()
            total += -(t * logp).sum()
            n += 1
    assert n == b * k - 2
    got = gender.heatmap_loss(jnp.asarray(maps, jnp.float32), jnp.asarray(kp, jnp.float32),
                              stride, sigma)  # fmt: skip
    np.testing.assert_allclose(got, total / n, rtol=1e-5)
    none = kp.copy()
    none[..., 2] = 0.0
    assert float(gender.heatmap_loss(jnp.asarray(maps), jnp.asarray(none), stride)) == 0.0


def test_mirrored_keypoints_follow_the_flipped_image() -> None:
    """A keypoint on a pixel's centre lands on the same pixel's centre after the image is
    flipped left-right (and left and right keypoints swap places); mirroring twice is the
    identity."""
    img = np.zeros((6, 10, 3), np.uint8)
    img[2, 3], img[4, 8] = 255, 128
    kp = np.array([[3.5, 2.5, 1.0], [8.5, 4.5, 1.0], [5.0, 1.0, 0.0]])
    m = gender.mirror_keypoints(kp, 10, np.array([1, 0, 2]))
    flipped = img[:, ::-1]
    for j, value in ((1, 255), (0, 128)):  # keypoint 1 is now the mirror of keypoint 0, ...
        x, y = m[j, :2]
        assert flipped[int(y), int(x), 0] == value
        assert x % 1 == 0.5 and y % 1 == 0.5
    np.testing.assert_array_equal(m[2], [5.0, 1.0, 0.0])
    np.testing.assert_allclose(gender.mirror_keypoints(m, 10, np.array([1, 0, 2])), kp)


def test_scratch_stage_heatmap_term() -> None:
    """With keypoints, the scratch objective adds ``heatmap_weight`` × the mean
    ``heatmap_loss`` of the 1×1-convolution maps of the chosen stages; a short run with
    flipped crops trains and moves the backbone."""
    from jsmplx.gender._network import _backbone_stages, init_head
    from jsmplx.gender._train import _aux_loss

    x, y = _toy(4, np.random.default_rng(8))
    xs, ys = gender.preprocess(x), jnp.asarray(y, jnp.int32)
    params = gender.init(jax.random.PRNGKey(3), 2)
    head = gender.replace_head(params, jax.random.PRNGKey(4), num_classes=0).fc
    heads = tuple(init_head(jax.random.PRNGKey(5 + s), 2 * 2**s, 3) for s in (1, 2))
    size = x.shape[1]
    kp = jnp.asarray(np.concatenate([np.random.default_rng(9).uniform(0, size, (4, 3, 2)),
                                     np.ones((4, 3, 1))], -1), jnp.float32)  # fmt: skip
    wd, aw, hw = jnp.asarray(1e-3), jnp.asarray(0.0), jnp.asarray(0.6)
    ref = gender.classifier_loss(params, xs, ys, 1e-3)[0]
    maps = _backbone_stages(params, xs, True)[1]
    hm = [gender.heatmap_loss(heads[i](maps[st]), kp, size / maps[st].shape[1], 1.0)
          for i, st in enumerate((1, 2))]  # fmt: skip
    got = _aux_loss((params, head, heads), xs, ys, jnp.zeros((4, 0)), wd, aw, kp, hw, (1, 2))[0]
    np.testing.assert_allclose(got, ref + 0.6 * (hm[0] + hm[1]) / 2, rtol=1e-6)
    cfg = gender.TrainConfig(width=2, epochs_per_lr=1, head_lrs=(1e-2,), full_lrs=(),
                             scratch_epochs=1, scratch_lr=1e-2, batch_size=4,
                             val_fraction=0.25)  # fmt: skip
    x8, y8 = _toy(8, np.random.default_rng(6))
    k8 = np.concatenate([np.random.default_rng(2).uniform(0, size, (8, 3, 2)),
                         np.ones((8, 3, 1))], -1)  # fmt: skip
    with pytest.raises(ValueError, match="keypoint_mirror"):
        gender.train(x8, y8, cfg, init_params=params, aux_keypoints=k8)
    res = gender.train(x8, y8, cfg, init_params=params, aux_keypoints=k8,
                       keypoint_mirror=[0, 2, 1])  # fmt: skip
    assert [h["stage"] for h in res.history] == ["scratch", "head"]
    moved = np.asarray(res.last_params.layers[0][0].conv1.weight)
    assert not np.array_equal(moved, np.asarray(params.layers[0][0].conv1.weight))


@pytest.fixture(scope="module")
def labelled_folder(tmp_path_factory) -> pathlib.Path:
    """Two frames of the male body, one of the female, in the data-folder layout, rendered as
    the demo classifier's training data (other seeds: unseen bodies, poses and cameras)."""
    from jsmplx import synthetic

    root = tmp_path_factory.mktemp("gdata")
    for g, n, seed in (("male", 2, 11), ("female", 1, 12)):
        frames = gender.render_frames(n, g, seed, image_size=(320, 320), fill=(0.9, 0.95),
                                      yaw_deg=30.0)  # fmt: skip
        for fr in frames:  # exact keypoints (no noise; confidence 1 where inside the image)
            kp = fr.ground_truth["keypoints"][0]
            fr.keypoints["people"][0].update(synthetic._frames.keypoint_json(kp))
        synthetic.write_frames(frames, root)
    return root


def test_label_folder_writes_gender_pd(labelled_folder, tmp_path) -> None:
    import shutil

    d = tmp_path / "d"
    shutil.copytree(labelled_folder, d)
    kp = d / "keypoints"
    legless = json.loads((kp / "female_00000_keypoints.json").read_text())
    person = legless["people"][0]
    pose = np.asarray(person["pose_keypoints_2d"]).reshape(25, 3)
    pose[[10, 11, 22, 23, 24]] = 0.0  # no right leg: fails §9.1
    second = dict(person, pose_keypoints_2d=pose.ravel().tolist())
    legless["people"].append(second)
    (kp / "female_00000_keypoints.json").write_text(json.dumps(legless))
    (kp / "broken_keypoints.json").write_text("{not json")
    (kp / "noimage_keypoints.json").write_text(json.dumps({"people": []}))
    logs: list[str] = []
    counts = gender.label_folder(d, log=logs.append)
    assert counts["files"] == 3 and counts["persons"] == 4 and counts["not_classified"] == 1
    assert any("broken_keypoints.json: not an OpenPose keypoint file" in m for m in logs)
    assert any("noimage_keypoints.json: no image" in m for m in logs)
    assert (kp / "broken_keypoints.json").read_text() == "{not json"
    out = json.loads((kp / "female_00000_keypoints.json").read_text())
    first, second = out["people"]
    assert second["gender_pd"] == "neutral" and second["gender_pd_conf"] is None
    assert first["pose_keypoints_2d"] == person["pose_keypoints_2d"]  # other fields kept
    for f in sorted(kp.glob("*_00*_keypoints.json")):
        for p in json.loads(f.read_text())["people"][:1]:
            label, conf = p["gender_pd"], p["gender_pd_conf"]
            assert 0.5 <= conf <= 1.0
            assert label == ("neutral" if conf < 0.9 else f.name.split("_")[0])


def test_cli_gender_float32_subprocess(labelled_folder, tmp_path) -> None:
    """``python -m jsmplx gender`` as users run it (float32, no x64): with threshold 0.5 every
    classified person gets a gendered label, and the files agree with the printed counts."""
    import shutil

    d = tmp_path / "d"
    shutil.copytree(labelled_folder, d)
    env = dict(os.environ, JAX_ENABLE_X64="0", PYTHONPATH=str(pathlib.Path(__file__).parents[1]))
    r = subprocess.run([sys.executable, "-m", "jsmplx", "gender", "--data-folder", str(d),
                        "--threshold", "0.5"], capture_output=True, text=True, env=env,
                       timeout=300)  # fmt: skip
    assert r.returncode == 0, r.stderr
    labels = [json.loads(f.read_text())["people"][0]["gender_pd"]
              for f in sorted((d / "keypoints").glob("*_keypoints.json"))]  # fmt: skip
    m, f = labels.count("male"), labels.count("female")
    assert m + f == 3
    assert f"3 persons in 3 files: {m} male, {f} female, 0 neutral" in r.stdout


def _compact_model_folder(folder: pathlib.Path) -> None:
    """SMPLX_{NEUTRAL,MALE,FEMALE}.npz from the compact golden model, each with its own
    template (scaled 1.0 / 1.1 / 0.9) so that the model a fit used can be told apart."""
    golden = pathlib.Path(__file__).parent / "golden"
    names = json.loads((golden / "smplx_cases.json").read_text())["vertex_ids"]
    ids = np.array([names[n] for n in jsmplx.VERTEX_JOINT_NAMES], np.int64)
    with np.load(golden / "model.npz") as z:
        arrays = {k: z[k] for k in z.files}
    folder.mkdir()
    for g, s in (("NEUTRAL", 1.0), ("MALE", 1.1), ("FEMALE", 0.9)):
        a = dict(arrays, v_template=arrays["v_template"] * s, vertex_joint_ids=ids)
        np.savez(folder / f"SMPLX_{g}.npz", **a)


def test_fit_uses_the_labelled_gender(labelled_folder, tmp_path) -> None:
    """gender → fit end to end: label_folder writes gender_pd; ``fit --gender-label pd`` loads
    SMPLX_<GENDER> from the model folder for each person and tints its overlay by gender."""
    import pickle
    import shutil

    from PIL import Image

    from jsmplx._cli import main

    d = tmp_path / "d"
    d.mkdir()
    for sub in ("images", "keypoints"):
        (d / sub).mkdir()
        for f in (labelled_folder / sub).glob("male_00000*"):  # one person: one compilation
            shutil.copy(f, d / sub / f.name)
    gender.label_folder(d, threshold=0.5, log=None)
    models = tmp_path / "models"
    _compact_model_folder(models)
    out = tmp_path / "out"
    code = main(["fit", "--data-folder", str(d), "--output-folder", str(out), "--model-folder",
                 str(models), "--gender-label", "pd", "--maxiters", "2", "--no-collision",
                 "--batch-size", "1", "--no-progress", "--no-compile-cache"])  # fmt: skip
    assert code == 0
    tint = {"male": lambda c: c[2] > c[0] + 20, "female": lambda c: c[0] > c[2] + 20}
    for f in sorted((d / "keypoints").glob("*_keypoints.json")):
        label = json.loads(f.read_text())["people"][0]["gender_pd"]
        stem = f.name[: -len("_keypoints.json")]
        with open(out / "results" / stem / "000.pkl", "rb") as fh:
            res = pickle.load(fh)
        assert res["gender"] == label
        side = np.asarray(Image.open(out / "images" / stem / "000" / "side.png"), float)
        body = side[(side < 250).any(-1)]
        assert tint[label](body.mean(0))


def test_shipped_demo_classifier_on_fresh_renders() -> None:
    """The shipped demo classifier as ``jsmplx gender`` uses it (threshold 0.9) on crops of 40
    renders per gender from a seed used neither in its training nor in its benchmarks'
    held-out sets: the issue's target of ≥ 95 % accuracy among the accepted crops, and an
    acceptance near the measured one (62 crops pass §9.1; measured: 69.4 % accepted, all of
    them right; benchmarks/RESULTS.md reports 96.9-97.0 % among 77.7-80.7 % on 512 / 521)."""
    xs, ys = [], []
    for label, g in enumerate(gender.CLASSES):
        crops, _ = gender.render_crops(40, g, seed=300_007 + 7919 * label)
        xs.append(crops)
        ys.append(np.full(len(crops), label))
    x, y = np.concatenate(xs), np.concatenate(ys)
    p = np.asarray(gender.classify_crops(gender.load_demo(), x))
    pred, ok = p.argmax(1), p.max(1) >= gender.THRESHOLD
    assert len(y) == 62
    assert ok.mean() >= 0.65
    assert (pred[ok] == y[ok]).mean() >= 0.95
