"""Forward and forward+grad throughput of the SMPL-X layer on an official-size model.

A random model with the official sizes (10,475 vertices, 20,908 faces, 486 pose dims, 10 + 10
blend shapes, 4 skinning joints a vertex) is written in the official ``.npz`` layout and read
through ``jsmplx.load_model``. With ``--torch-python PATH`` (a Python that has ``torch`` and
``smplx``), the PyTorch ``smplx.SMPLX`` layer is timed on the same file in the same run.

    python -m benchmarks.forward [--quick] [--torch-python /path/to/python]
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import resource
import subprocess
import tempfile
import textwrap
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

import jsmplx
from jsmplx import SMPLX_PARENTS

from ._common import append_results, command_line, timeit

NV, NF = 10475, 20908


def write_official_size_model(folder: pathlib.Path, seed: int = 0) -> pathlib.Path:
    """A random SMPL-X file of the official sizes, in the official key layout."""
    rng = np.random.default_rng(seed)
    w = np.zeros((NV, 55), np.float32)
    for v in range(0, NV):
        js = rng.choice(55, 4, replace=False)
        w[v, js] = rng.dirichlet(np.ones(4))
    jr = np.zeros((55, NV), np.float32)
    for j in range(55):
        vs = rng.choice(NV, 12, replace=False)
        jr[j, vs] = rng.dirichlet(np.ones(12))
    raw = dict(
        v_template=rng.normal(size=(NV, 3)).astype(np.float32) * 0.3,
        f=rng.integers(0, NV, size=(NF, 3)).astype(np.uint32),
        shapedirs=rng.normal(size=(NV, 3, 20)).astype(np.float32) * 1e-2,
        posedirs=rng.normal(size=(NV, 3, 486)).astype(np.float32) * 1e-3,
        J_regressor=jr,
        weights=w,
        kintree_table=np.stack([np.array(SMPLX_PARENTS) % 4294967296, np.arange(55)]).astype(
            np.int64
        ),
        hands_componentsl=np.linalg.qr(rng.normal(size=(45, 45)))[0].astype(np.float32),
        hands_componentsr=np.linalg.qr(rng.normal(size=(45, 45)))[0].astype(np.float32),
        hands_meanl=rng.normal(size=45).astype(np.float32) * 0.1,
        hands_meanr=rng.normal(size=45).astype(np.float32) * 0.1,
        lmk_faces_idx=rng.integers(0, NF, 51),
        lmk_bary_coords=rng.dirichlet(np.ones(3), 51).astype(np.float32),
        dynamic_lmk_faces_idx=rng.integers(0, NF, (79, 17)),
        dynamic_lmk_bary_coords=rng.dirichlet(np.ones(3), (79, 17)).astype(np.float32),
    )
    path = folder / "SMPLX_NEUTRAL.npz"
    np.savez(path, **raw)
    return path


def _params(batch: int, seed: int = 1) -> jsmplx.SMPLXParams:
    rng = np.random.default_rng(seed)

    def r(*shape, s=0.2):
        return jnp.asarray(rng.normal(size=(batch, *shape)) * s, jnp.float32)

    return jsmplx.SMPLXParams(
        betas=r(10, s=1.0), expression=r(10, s=1.0), global_orient=r(3), body_pose=r(63),
        left_hand_pose=r(6), right_hand_pose=r(6), jaw_pose=r(3), leye_pose=r(3),
        reye_pose=r(3), transl=r(3),
    )  # fmt: skip


def _plain_rodrigues(aa: jax.Array) -> jax.Array:
    """(N, 3) axis-angle → (N, 3, 3), the textbook formula with an epsilon in the angle."""
    angle = jnp.linalg.norm(aa + 1e-8, axis=1, keepdims=True)
    k = aa / angle
    c, s = jnp.cos(angle)[:, :, None], jnp.sin(angle)[:, :, None]
    zero = jnp.zeros_like(k[:, 0])
    kx = jnp.stack([zero, -k[:, 2], k[:, 1], k[:, 2], zero, -k[:, 0], -k[:, 1], k[:, 0], zero], 1)
    kx = kx.reshape(-1, 3, 3)
    return jnp.eye(3, dtype=aa.dtype) + s * kx + (1 - c) * kx @ kx


def plain_lbs(
    model: jsmplx.SMPLXModel, params: jsmplx.SMPLXParams, posedirs: jax.Array | None = None
) -> tuple[jax.Array, ...]:
    """Baseline: linear blend skinning written plainly in JAX, batched by hand (no vmap), the
    way the PyTorch layer does it: dense (B, V, J) × (B, J, 16) skinning matrices, 4 × 4
    homogeneous transforms, a joint-by-joint kinematic chain. Same outputs as
    ``jsmplx.forward`` (vertices; joints, vertex joints, landmarks). ``posedirs`` ``(P, V·3)``
    in the file's order (default ``model.posedirs``, a view computed from jsmplx's own layout:
    pass it precomputed so the baseline does not pay for that transpose)."""
    if posedirs is None:
        posedirs = model.posedirs
    pose = jax.vmap(jsmplx.full_pose, in_axes=(None, 0))(model, params)
    b = pose.shape[0]
    coeffs = jnp.concatenate([params.betas, params.expression], axis=1)
    v_shaped = model.v_template + jnp.einsum("bl,mkl->bmk", coeffs, model.shapedirs)
    joints = jnp.einsum("bik,ji->bjk", v_shaped, model.j_regressor)
    rot = _plain_rodrigues(pose.reshape(-1, 3)).reshape(b, -1, 3, 3)
    feature = (rot[:, 1:] - jnp.eye(3, dtype=rot.dtype)).reshape(b, -1)
    v_posed = v_shaped + (feature @ posedirs).reshape(b, -1, 3)
    parents = np.array(model.parents)
    rel = joints.at[:, 1:].add(-joints[:, parents[1:]])
    bottom = jnp.broadcast_to(jnp.array([0.0, 0.0, 0.0, 1.0], rot.dtype), (*rel.shape[:2], 1, 4))
    local = jnp.concatenate([jnp.concatenate([rot, rel[..., None]], -1), bottom], -2)
    chain = [local[:, 0]]
    for i in range(1, len(parents)):
        chain.append(chain[parents[i]] @ local[:, i])
    world = jnp.stack(chain, axis=1)
    posed_joints = world[:, :, :3, 3]
    jh = jnp.concatenate([joints, jnp.zeros_like(joints[..., :1])], -1)
    corr = jnp.einsum("bjxy,bjy->bjx", world, jh)
    rel_t = world.at[:, :, :, 3].add(-corr)
    t = jnp.einsum("vj,bjc->bvc", model.lbs_weights, rel_t.reshape(b, -1, 16)).reshape(b, -1, 4, 4)
    vh = jnp.concatenate([v_posed, jnp.ones_like(v_posed[..., :1])], -1)
    verts = jnp.einsum("bvac,bvc->bva", t, vh)[..., :3]
    tri = verts[:, model.faces[model.lmk_faces_idx]]
    lmk = jnp.einsum("blcd,lc->bld", tri, model.lmk_bary_coords)
    out_j = jnp.concatenate([posed_joints, verts[:, model.vertex_joint_ids], lmk], axis=1)
    return verts + params.transl[:, None], out_j + params.transl[:, None]


def _jax_programs(model: jsmplx.SMPLXModel) -> dict[str, tuple]:
    """Compiled forward and forward+grad of jsmplx and of the plain-JAX baseline."""

    def fwd_j(params):
        out = jax.vmap(jsmplx.forward, in_axes=(None, 0))(model, params)
        return out.vertices, out.joints

    posedirs = jnp.asarray(np.asarray(model.posedirs))  # the file's layout, made once

    def fwd_p(params):
        return plain_lbs(model, params, posedirs)

    progs = {}
    for name, fwd in (("jsmplx", fwd_j), ("plain", fwd_p)):

        def loss(params, fwd=fwd):
            v, j = fwd(params)
            return jnp.sum(v**2) + jnp.sum(j**2)

        progs[name] = (jax.jit(fwd), jax.jit(jax.value_and_grad(loss)))
    return progs


def bench_jax_round(
    progs: dict[str, tuple], batches: list[int], repeat: int
) -> dict[str, dict[int, tuple[float, float]]]:
    """One round of bodies/s (forward, forward+grad) of every program at every batch size."""
    res: dict[str, dict[int, tuple[float, float]]] = {n: {} for n in progs}
    for b in batches:
        p = _params(b)
        for name, (fwd, grad) in progs.items():
            tf = timeit(lambda p=p, fwd=fwd: fwd(p), repeat=repeat, min_time=0.3)
            tg = timeit(lambda p=p, grad=grad: grad(p), repeat=repeat, min_time=0.3)
            res[name][b] = (b / tf, b / tg)
    return res


_TORCH_SCRIPT = textwrap.dedent(
    """
    import json, sys, time, torch, smplx
    torch.set_num_threads(int(sys.argv[3]))
    folder, batches = sys.argv[1], json.loads(sys.argv[2])
    out = {}
    for b in batches:
        m = smplx.SMPLX(folder, batch_size=b, num_pca_comps=6, num_betas=10,
                        num_expression_coeffs=10)
        g = torch.Generator().manual_seed(0)
        kw = {k: (torch.randn(b, n, generator=g) * s).requires_grad_(True) for k, n, s in [
            ("betas", 10, 1.0), ("expression", 10, 1.0), ("global_orient", 3, .2),
            ("body_pose", 63, .2), ("left_hand_pose", 6, .2), ("right_hand_pose", 6, .2),
            ("jaw_pose", 3, .2), ("leye_pose", 3, .2), ("reye_pose", 3, .2),
            ("transl", 3, .2)]}
        def fwd():
            with torch.no_grad():
                return m(**kw)
        def fg():
            o = m(**kw)
            l = (o.vertices ** 2).sum() + (o.joints ** 2).sum()
            l.backward()
        res = []
        for fn in (fwd, fg):
            fn()
            best = 1e9
            for _ in range(5):
                t0 = time.perf_counter(); n = 0
                while time.perf_counter() - t0 < 0.5:
                    fn(); n += 1
                best = min(best, (time.perf_counter() - t0) / n)
            res.append(b / best)
        out[b] = res
    print(json.dumps({"torch": torch.__version__, "res": out}))
    """
)


def page_faults(fn: Any, calls: int = 5) -> tuple[float, float, float]:
    """Minor page faults, system (kernel) CPU seconds and wall seconds per call of ``fn``,
    over ``calls`` calls after a warm one (``getrusage`` of this process): the kernel's work
    of handing fresh, zeroed pages to each call's large buffers."""
    jax.block_until_ready(fn())
    r0, t0 = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
    for _ in range(calls):
        jax.block_until_ready(fn())
    wall = (time.perf_counter() - t0) / calls
    r1 = resource.getrusage(resource.RUSAGE_SELF)
    return (r1.ru_minflt - r0.ru_minflt) / calls, (r1.ru_stime - r0.ru_stime) / calls, wall


def bench_torch(python: str, folder: pathlib.Path, batches: list[int]) -> dict | None:
    try:
        proc = subprocess.run(
            [python, "-c", _TORCH_SCRIPT, str(folder), json.dumps(batches), str(os.cpu_count())],
            capture_output=True,
            text=True,
            timeout=1800,
            check=True,
        )
    except (OSError, subprocess.SubprocessError) as e:
        print(f"torch baseline not measured: {e}")
        return None
    data = json.loads(proc.stdout.strip().splitlines()[-1])
    for b, (f, g) in data["res"].items():
        print(f"torch B={int(b):4d}: forward {f:8.1f} bodies/s, forward+grad {g:8.1f} bodies/s")
    return data


def _median(values: list[float]) -> float:
    return float(np.median(np.asarray(values)))


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="B = 1 and 64 only, best of 3")
    ap.add_argument("--torch-python", help="a Python with torch and smplx for the baseline")
    ap.add_argument("--rounds", type=int, default=3, help="interleaved rounds (median taken)")
    ap.add_argument("--no-record", action="store_true", help="do not append to RESULTS.md")
    args = ap.parse_args(argv)
    batches = [1, 64] if args.quick else [1, 16, 64, 256]
    load0 = os.getloadavg()
    rounds: list[dict] = []
    torch_rounds: list[dict] = []
    with tempfile.TemporaryDirectory() as tmp:
        folder = pathlib.Path(tmp)
        path = write_official_size_model(folder)
        progs = _jax_programs(jsmplx.load_model(path))
        pbig = _params(batches[-1])
        faults = {name: page_faults(lambda g=progs[name][1]: g(pbig)) for name in progs}
        p2 = _params(2)
        for a, b in zip(progs["jsmplx"][0](p2), progs["plain"][0](p2), strict=True):
            np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-4, atol=1e-4)
        for r in range(args.rounds):  # interleaved: jax, torch, jax, torch, ...
            rounds.append(bench_jax_round(progs, batches, repeat=3 if args.quick else 5))
            if args.torch_python:
                t = bench_torch(args.torch_python, folder, batches)
                if t is not None:
                    torch_rounds.append(t)
            print(f"round {r + 1}/{args.rounds} done", flush=True)
    load1 = os.getloadavg()
    med = {
        name: {
            b: tuple(_median([rd[name][b][k] for rd in rounds]) for k in (0, 1)) for b in batches
        }
        for name in progs
    }
    have_torch = bool(torch_rounds)
    tmed = (
        {b: tuple(_median([t["res"][str(b)][k] for t in torch_rounds]) for k in (0, 1))
         for b in batches}
        if have_torch else {}
    )  # fmt: skip
    head = ("| B | jsmplx forward | jsmplx fwd+grad | plain-JAX LBS forward | plain fwd+grad |"
            " jsmplx / plain (fwd+grad) |")  # fmt: skip
    sep = "|---|---|---|---|---|---|"
    if have_torch:
        head += " smplx/torch forward | smplx/torch fwd+grad | jsmplx / torch (fwd+grad) |"
        sep += "---|---|---|"
    rows = [head, sep]
    for b in batches:
        f, g = med["jsmplx"][b]
        pf, pg = med["plain"][b]
        row = f"| {b} | {f:.1f} | {g:.1f} | {pf:.1f} | {pg:.1f} | {g / pg:.2f}× |"
        if have_torch:
            tf, tg = tmed[b]
            row += f" {tf:.1f} | {tg:.1f} | {g / tg:.2f}× |"
        rows.append(row)
        print(row)
    body = (
        f"Random SMPL-X model of official size: {NV} vertices, {NF} faces, 486 pose dims, "
        "10 + 10 blend shapes, 6 hand PCA components, float32; bodies/s. forward+grad = value "
        "and gradient of Σ|v|² + Σ|J|² w.r.t. all parameters. Baselines in the same run: a "
        "plain-JAX LBS (benchmarks/forward.py `plain_lbs`: hand-batched, dense 4×4 skinning, "
        "joint-by-joint chain)"
        + (f" and smplx (PyTorch {torch_rounds[0]['torch']}) on the same file" if have_torch
           else "; no PyTorch baseline in this run")
        + f". Median of {args.rounds} interleaved rounds (each the best of several timed "
        f"calls). Load average (1 min) {load0[0]:.1f} at the start, {load1[0]:.1f} at the end "
        f"on {os.cpu_count()} cores: the machine was shared, the numbers are upper bounds on "
        "the time (lower bounds on the speed).\n\n" + "\n".join(rows)
        + f"\n\nPage faults per forward+grad call at B = {batches[-1]} (5 calls, `getrusage`; "
        "each call's large buffers are fresh pages the kernel zeroes on first touch): "
        + "; ".join(f"{name} {n:.0f} minor faults, {1e3 * sys_s:.1f} ms system CPU in "
                    f"{1e3 * wall:.1f} ms wall" for name, (n, sys_s, wall) in faults.items())
        + "."
    )  # fmt: skip
    if not args.no_record:
        cmd = command_line("forward", argv)
        append_results("Forward pass", body, cmd)


if __name__ == "__main__":
    main()
