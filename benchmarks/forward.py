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
import pathlib
import subprocess
import tempfile
import textwrap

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


def bench_jax(
    path: pathlib.Path, batches: list[int], repeat: int = 5
) -> dict[int, tuple[float, float]]:
    model = jsmplx.load_model(path)
    fwd = jax.jit(jax.vmap(jsmplx.forward, in_axes=(None, 0)))

    def loss(params):
        out = jax.vmap(jsmplx.forward, in_axes=(None, 0))(model, params)
        return jnp.sum(out.vertices**2) + jnp.sum(out.joints**2)

    grad = jax.jit(jax.value_and_grad(loss))
    res = {}
    for b in batches:
        p = _params(b)
        tf = timeit(lambda p=p: fwd(model, p), repeat=repeat)
        tg = timeit(lambda p=p: grad(p), repeat=repeat)
        res[b] = (b / tf, b / tg)
        print(f"jax   B={b:4d}: forward {b / tf:8.1f} bodies/s, "
              f"forward+grad {b / tg:8.1f} bodies/s")  # fmt: skip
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


def bench_torch(python: str, folder: pathlib.Path, batches: list[int]) -> dict | None:
    import os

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


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="B = 1 and 64 only, best of 3")
    ap.add_argument("--torch-python", help="a Python with torch and smplx for the baseline")
    ap.add_argument("--no-record", action="store_true", help="do not append to RESULTS.md")
    args = ap.parse_args(argv)
    batches = [1, 64] if args.quick else [1, 16, 64, 256]
    with tempfile.TemporaryDirectory() as tmp:
        folder = pathlib.Path(tmp)
        path = write_official_size_model(folder)
        res = bench_jax(path, batches, repeat=3 if args.quick else 5)
        torch_res = bench_torch(args.torch_python, folder, batches) if args.torch_python else None
    torch_head = " smplx/torch forward | smplx/torch forward+grad | ratio (fwd+grad) |"
    rows = ["| B | jsmplx forward (bodies/s) | jsmplx forward+grad (bodies/s) |"
            + (torch_head if torch_res else ""),
            "|---|---|---|" + ("---|---|---|" if torch_res else "")]  # fmt: skip
    for b in batches:
        f, g = res[b]
        row = f"| {b} | {f:.1f} | {g:.1f} |"
        if torch_res:
            tf, tg = torch_res["res"][str(b)]
            row += f" {tf:.1f} | {tg:.1f} | {g / tg:.2f}× |"
        rows.append(row)
    body = (
        f"Random SMPL-X model of official size: {NV} vertices, {NF} faces, 486 pose dims, "
        "10 + 10 blend shapes, 6 hand PCA components, float32. forward+grad = value and gradient "
        "of Σ|v|² + Σ|J|² w.r.t. all parameters."
        + (f" Baseline: smplx (PyTorch {torch_res['torch']}) on the same file, same machine, "
           "same run." if torch_res else " No PyTorch baseline in this run.")
        + "\n\n" + "\n".join(rows)
    )  # fmt: skip
    if not args.no_record:
        cmd = command_line("forward", argv)
        append_results("Forward pass", body, cmd)


if __name__ == "__main__":
    main()
