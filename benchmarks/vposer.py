"""VPoser decode throughput (latents/s) at B = 1 and B = 1,024, against plain numpy.

The shipped demo prior (v2 sizes: 32 → 512 → 512 → 126, 6D → matrix → axis-angle) is decoded
by ``jax.jit(jax.vmap(jsmplx.vposer.decode))`` in float32; the baseline in the same run is an
explicit numpy float32 evaluation of the same decoder (matrix output and the torchgeometry-style
quaternion → axis-angle step). Results are appended to ``benchmarks/RESULTS.md``.

    python -m benchmarks.vposer [--no-write]
"""

from __future__ import annotations

import argparse
import os

import jax
import jax.numpy as jnp
import numpy as np

from jsmplx import vposer

from ._common import append_results, command_line, timeit


def _np_decoder(params: vposer.VPoserParams):  # noqa: ANN202
    w = {n: (np.asarray(getattr(params, n).weight), np.asarray(getattr(params, n).bias))
         for n in ("dec_fc1", "dec_fc2", "dec_out")}  # fmt: skip
    slope = 0.2 if params.version == 1 else 0.01

    def leaky(x: np.ndarray) -> np.ndarray:
        return np.where(x >= 0, x, slope * x)

    def decode(z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        h = leaky(z @ w["dec_fc1"][0].T + w["dec_fc1"][1])
        h = leaky(h @ w["dec_fc2"][0].T + w["dec_fc2"][1])
        m = (h @ w["dec_out"][0].T + w["dec_out"][1]).reshape(len(z), 21, 3, 2)
        a, b = m[..., 0], m[..., 1]
        b1 = a / np.maximum(np.linalg.norm(a, axis=-1, keepdims=True), 1e-12)
        c = b - np.sum(b1 * b, -1, keepdims=True) * b1
        b2 = c / np.maximum(np.linalg.norm(c, axis=-1, keepdims=True), 1e-12)
        rot = np.stack([b1, b2, np.cross(b1, b2)], axis=-1)
        # axis-angle from the (here always well-defined) trace branch plus the log map
        cos = np.clip((np.trace(rot, axis1=-2, axis2=-1) - 1) / 2, -1, 1)
        ang = np.arccos(cos)
        v = np.stack([rot[..., 2, 1] - rot[..., 1, 2], rot[..., 0, 2] - rot[..., 2, 0],
                      rot[..., 1, 0] - rot[..., 0, 1]], -1)  # fmt: skip
        s = np.sin(ang)
        k = np.where(s > 1e-6, ang / (2 * np.where(s > 1e-6, s, 1.0)), 0.5)
        return v * k[..., None], rot

    return decode


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--no-write", action="store_true", help="print only, do not append")
    args = ap.parse_args(argv)

    params = vposer.load_demo(jnp.float32)
    jdecode = jax.jit(jax.vmap(vposer.decode, (None, 0)))
    npdecode = _np_decoder(params)
    rows = []
    for b in (1, 1024):
        z = np.random.default_rng(0).normal(size=(b, 32)).astype(np.float32)
        zj = jnp.asarray(z)
        # same outputs (up to the axis-angle method near π, absent here)
        ref_aa, ref_rot = npdecode(z)
        got_aa, got_rot = jdecode(params, zj)
        err = float(np.abs(np.asarray(got_rot) - ref_rot).max())
        t_jax = timeit(lambda zj=zj: jdecode(params, zj))
        t_np = timeit(lambda z=z: npdecode(z))
        rows.append((b, b / t_jax, b / t_np, t_np / t_jax, t_jax * 1e3, err))
    body = [
        "Decode of the shipped demo prior (v2: 32 → 512 → 512 → 126 → 21 rotations + axis-angle),"
        " float32, best of 5; baseline: the same decoder in plain numpy in the same run."
        f" Load average at the start: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores.",
        "",
        "| B | jsmplx latents/s | numpy latents/s | speed-up | jsmplx ms/call | max ΔR |",
        "|---:|---:|---:|---:|---:|---:|",
    ]
    for b, tj, tn, ratio, ms, err in rows:
        body.append(f"| {b} | {tj:,.0f} | {tn:,.0f} | {ratio:.2f}× | {ms:.3f} | {err:.1e} |")
    text = "\n".join(body)
    print(text)
    if not args.no_write:
        append_results("VPoser", text, command_line("vposer", argv))


if __name__ == "__main__":
    main()
