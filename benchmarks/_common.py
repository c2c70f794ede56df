"""Shared helpers of the benchmark scripts: environment record, timing, RESULTS.md."""

from __future__ import annotations

import datetime
import os
import pathlib
import platform
import time
from collections.abc import Callable
from typing import Any

RESULTS = pathlib.Path(__file__).resolve().parent / "RESULTS.md"


def environment() -> dict[str, str]:
    """Device, library versions and machine facts recorded with every result."""
    import jax
    import numpy as np

    dev = jax.devices()[0]
    info = {
        "date": datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC"),
        "device": f"{dev.platform}:{getattr(dev, 'device_kind', '')} x{jax.device_count()}",
        "cpu_cores": str(os.cpu_count()),
        "machine": platform.machine(),
        "cpu": cpu_model(),
        "malloc": malloc_setting(),
        "python": platform.python_version(),
        "jax": jax.__version__,
        "numpy": np.__version__,
    }
    for mod in ("ml_dtypes", "optimistix", "jaxopt"):
        try:
            info[mod] = __import__(mod).__version__
        except Exception:  # noqa: BLE001
            pass
    return info


def cpu_model() -> str:
    """The CPU's model name and its widest x86 vector extension (``avx512f``, ``avx2``…) from
    ``/proc/cpuinfo``: XLA:CPU, numpy and OpenBLAS pick their kernels by it, so round-off, and
    with it a fit's basin, can differ between CPUs. ``platform.processor()`` elsewhere."""
    try:
        text = pathlib.Path("/proc/cpuinfo").read_text()
    except OSError:
        return platform.processor() or "unknown"
    name, flags = "unknown", set()
    for line in text.splitlines():
        key, _, value = line.partition(":")
        if key.strip() == "model name" and name == "unknown":
            name = " ".join(value.split())
        elif key.strip() == "flags" and not flags:
            flags = set(value.split())
    simd = next((f for f in ("avx512f", "avx2", "avx", "sse4_2") if f in flags), "")
    return f"{name} ({simd})" if simd else name


def malloc_setting() -> str:
    """How the C allocator hands out the large buffers of an XLA:CPU call: ``GLIBC_TUNABLES``
    when set (``glibc.malloc.hugetlb=1`` backs large blocks with transparent huge pages) and
    the kernel's transparent-huge-page mode. Each large temporary of a call is fresh memory
    whose pages the kernel zeroes on first touch, so this setting changes the speed of
    single compiled calls (``benchmarks.forward``); see RESULTS.md, "Page faults"."""
    try:
        text = pathlib.Path("/sys/kernel/mm/transparent_hugepage/enabled").read_text()
        mode = text.split("[", 1)[1].split("]", 1)[0] if "[" in text else text.strip()
    except OSError:
        mode = "n/a"
    return f"GLIBC_TUNABLES={os.environ.get('GLIBC_TUNABLES', '')!r}, THP {mode}"


def env_line() -> str:
    return "; ".join(f"{k} {v}" for k, v in environment().items())


def timeit(fn: Callable[[], Any], *, repeat: int = 5, min_time: float = 0.5) -> float:
    """Best wall time in seconds of ``fn()`` (results blocked on), after one warm-up call."""
    import jax

    jax.block_until_ready(fn())
    best = float("inf")
    for _ in range(repeat):
        n = 0
        t0 = time.perf_counter()
        while True:
            jax.block_until_ready(fn())
            n += 1
            dt = time.perf_counter() - t0
            if dt >= min_time:
                break
        best = min(best, dt / n)
    return best


def command_line(module: str, argv: list[str] | None = None) -> str:
    """The command that reproduces this run: ``python -m benchmarks.<module>`` and its
    arguments (``argv``, default ``sys.argv[1:]``), without the no-record flags."""
    import sys

    args = sys.argv[1:] if argv is None else argv
    keep = [a for a in args if a not in ("--no-write", "--no-record")]
    return " ".join([f"python -m benchmarks.{module}", *keep])


def append_results(section: str, body: str, command: str) -> None:
    """Append a dated section to ``benchmarks/RESULTS.md`` (never rewrites earlier ones)."""
    if not RESULTS.exists():
        RESULTS.write_text(
            "# jsmplx benchmark results\n\nEach section is appended by the script named in it.\n"
        )
    head = f"\n## {section}\n\nCommand: `{command}`  \nEnvironment: {env_line()}\n\n"
    with RESULTS.open("a") as f:
        f.write(head + body.rstrip() + "\n")


def body_error_mm(joints: Any, gt: Any) -> Any:
    """Per-person body PA-MPJPE in mm: the first 22 joints (pelvis … wrists) of ``joints`` and
    ``gt``, similarity-aligned (:func:`jsmplx.evaluate.pa_mpjpe`)."""
    import numpy as np

    from jsmplx import evaluate

    nb = 22
    pred, true = np.asarray(joints)[:, :nb], np.asarray(gt)[:, :nb]
    return np.asarray(evaluate.pa_mpjpe(pred, true)) * 1000.0


def report(section: str, body: str, module: str, argv: list[str] | None, write: bool,
           t_start: float) -> None:  # fmt: skip
    """Print ``body`` with the wall time since ``t_start`` and the load average, and append it
    to RESULTS.md under ``section`` when ``write``."""
    load = os.getloadavg()
    body = (f"{body.rstrip()}\n\nWall time {time.perf_counter() - t_start:.0f} s; load "
            f"average at the end {load[0]:.1f} / {load[1]:.1f} / {load[2]:.1f}.\n")  # fmt: skip
    print(body)
    if write:
        append_results(section, body, command_line(module, argv))


def fit_options(iters: int | None = None, **kw: Any) -> Any:
    """:class:`jsmplx._fit.FitOptions` of a benchmark's iteration budget.

    ``iters=None`` keeps the library's default budget; an int ``N`` gives ``N`` L-BFGS
    iterations to the plain stages and ``min(N, default)`` to the camera and collision stages
    (so ``N = 150`` is the default budget and a small ``N`` shrinks every stage). ``kw`` are
    further FitOptions fields.
    """
    from jsmplx import FitOptions

    d = FitOptions()
    if iters is not None:
        kw = {"max_iters": iters, "camera_iters": min(iters, d.camera_iters),
              "collision_iters": min(iters, d.collision_iters or iters), **kw}  # fmt: skip
    return FitOptions(**kw)


def budget_text(opts: Any) -> str:
    """The iteration budget of FitOptions ``opts`` in words, for the tables' captions."""
    coll = opts.max_iters if opts.collision_iters is None else opts.collision_iters
    return (f"{opts.max_iters} L-BFGS iterations per stage, {coll} in the collision stages, "
            f"{opts.camera_iters} in the camera stage")  # fmt: skip


def fit_each_hypothesis(
    problem: Any, targets: Any, sizes: Any, focal: Any, gt: Any, k: int, opts: Any
) -> tuple[Any, Any]:
    """Every one of the first ``k`` hypotheses of every person as its own row
    (:func:`jsmplx.fit_rows`, the default schedule in float32, no search): the body PA-MPJPE
    ``(P, k)`` in mm (22 body joints against ``gt``) and the row results, person-major."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    import jsmplx
    from jsmplx import evaluate

    hyp = jsmplx.make_hypotheses(problem, k)
    sched = jsmplx.default_schedule(jnp.float32)
    p = len(targets)
    rep = lambda x: np.repeat(np.asarray(x), k, axis=0)  # noqa: E731
    data, _ = jsmplx.prepare_frames(rep(targets), rep(sizes), rep(focal), np.float32)
    res = jax.block_until_ready(jsmplx.fit_rows(
        problem, sched, data, jnp.tile(hyp.orient, (p, 1)), opts.for_schedule(sched),
        jnp.tile(hyp.body, (p, 1))))  # fmt: skip
    err = evaluate.pa_mpjpe(np.asarray(res.joints)[:, :22], rep(np.asarray(gt)[:, :22])) * 1000.0
    return err.reshape(p, k), res
