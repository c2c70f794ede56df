"""A fit split over two processes equals the single-process fit.

Two local processes start ``jax.distributed`` on the CPU (coordinator on 127.0.0.1, a free
port) and each fits its share of one data folder into one shared output folder
(:func:`jsmplx._data.process_share`). The oracle is a single-process ``jsmplx fit`` of the same
folder: the same files must exist, the fitted parameters must be equal, and the per-process
summaries must list every person exactly once (no frame fitted, so no file written, twice).
A tiny fit (one L-BFGS iteration a stage, no collision, no rendering) keeps it cheap; the
compiled program is shared through one compile cache folder.
"""

from __future__ import annotations

import json
import os
import pathlib
import socket
import subprocess
import sys

import numpy as np

from jsmplx._data import ScanResult, process_share, summary_name

ROOT = pathlib.Path(__file__).resolve().parents[1]
FIT = ["--maxiters", "1", "--no-collision", "--no-render", "--no-ply", "--batch-size", "2",
       "--no-progress", "-q"]  # fmt: skip


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _env(cache: pathlib.Path) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    env["JSMPLX_CACHE"] = str(cache)
    env.pop("JAX_ENABLE_X64", None)  # float32, as users run it
    env["XLA_FLAGS"] = "--xla_force_host_platform_device_count=1"
    return env


def _fit_cmd(data: pathlib.Path, out: pathlib.Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "jsmplx", "fit", "--data-folder", str(data),
            "--output-folder", str(out), *FIT, *extra]  # fmt: skip


def _files(out: pathlib.Path) -> set[str]:
    return {
        str(p.relative_to(out))
        for p in out.rglob("*")
        if p.is_file() and not p.name.startswith("summary")
    }


def test_process_share_partitions_frames() -> None:
    frames = [f"f{k:02d}" for k in range(7)]
    scan = ScanResult(frames=frames)
    shares = [process_share(scan, i, 3).frames for i in range(3)]
    assert sorted(sum(shares, [])) == frames  # every frame in exactly one share
    assert [len(s) for s in shares] == [3, 2, 2]  # balanced: round robin over sorted names
    assert process_share(scan, 0, 1) is scan
    assert summary_name(0, 1) == "summary.json"
    assert summary_name(1, 2) == "summary.001-of-002.json"


def test_shards_into_one_folder_equal_one_run(tmp_path: pathlib.Path) -> None:
    # --shard I/N (a SLURM array) with the fake engine of test_cli: the pipeline's split alone
    from test_cli import _fit, _good_folder

    data = tmp_path / "data"
    _good_folder(data, n=5)
    assert _fit(data, tmp_path / "one", "-q") == 0
    assert [_fit(data, tmp_path / "split", "-q", "--shard", f"{i}/3") for i in range(3)] == [0] * 3
    assert _files(tmp_path / "split") == _files(tmp_path / "one")
    parts = [json.loads((tmp_path / "split" / summary_name(i, 3)).read_text()) for i in range(3)]
    fitted = [(e["frame"], e["person"]) for s in parts for e in s["fitted"]]
    one = json.loads((tmp_path / "one" / "summary.json").read_text())
    assert len(fitted) == len(set(fitted))
    assert sorted(fitted) == sorted((e["frame"], e["person"]) for e in one["fitted"])
    assert _fit(data, tmp_path / "bad", "-q", "--shard", "3/3") == 2  # usage error


def test_two_processes_equal_one(tmp_path: pathlib.Path) -> None:
    from jsmplx._demo import write_demo_frames

    data = tmp_path / "data"
    write_demo_frames(data, 4, seed=3)
    env = _env(tmp_path / "cache")
    single = tmp_path / "single"
    subprocess.run(_fit_cmd(data, single), env=env, check=True, timeout=1200)

    shared = tmp_path / "shared"
    port = _free_port()
    procs = [
        subprocess.Popen(
            _fit_cmd(
                data,
                shared,
                "--coordinator",
                f"127.0.0.1:{port}",
                "--num-processes",
                "2",
                "--process-id",
                str(i),
            ),  # fmt: skip
            env=env,
        )
        for i in range(2)
    ]
    codes = [p.wait(timeout=1200) for p in procs]
    assert codes == [0, 0]

    assert _files(shared) == _files(single)
    summaries = [json.loads((shared / summary_name(i, 2)).read_text()) for i in range(2)]
    assert not (shared / "summary.json").exists()
    fitted = [(e["frame"], e["person"]) for s in summaries for e in s["fitted"]]
    assert len(fitted) == len(set(fitted)) == 4  # each person fitted by exactly one process
    assert [s["frames"]["fitted"] for s in summaries] == [2, 2]
    one = json.loads((single / "summary.json").read_text())
    assert sorted(fitted) == sorted((e["frame"], e["person"]) for e in one["fitted"])
    for rel in sorted(_files(single)):
        if not rel.endswith(".npz"):
            continue
        a, b = np.load(single / rel), np.load(shared / rel)
        assert set(a.files) == set(b.files)
        for k in a.files:
            if a[k].dtype.kind in "fc":
                # same program, same rows, another batch slot: measured bitwise equal (4
                # frames, 2 processes); the tolerance only allows float32 rounding
                np.testing.assert_allclose(b[k], a[k], rtol=1e-5, atol=1e-6, err_msg=f"{rel}:{k}")
            else:
                np.testing.assert_array_equal(b[k], a[k], err_msg=f"{rel}:{k}")
