"""benchmarks/paper_tables.py --ray: two real cells on a real Ray head started here, on loopback.

The same two tiny cells (push, `sgd`, 1 demo, 2 training steps, 1 evaluation episode: the
main and the region experiments' k = 1, which share one checkpoint and one evaluation, as the
script shares them, under its locks) run once through the local process pool and once through
`--ray`, each into its own results folder with its own caches; the cell files must agree
except for timings, the host and where the checkpoint lies. Skipped where Ray is not installed
(the `ray` extra). The evaluation episode (200 steps of a barely trained policy) is most of the
cost: about 40 s a run on a 2-core machine with other jobs, several minutes when it is swamped.
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

pytest.importorskip("ray", reason="Ray is not installed (pip install -e '.[ray]'): the --ray path is not tested")

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "benchmarks" / "paper_tables.py"
CELLS = ["--experiments", "main,region", "--tasks", "push", "--presets", "sgd", "--seeds", "0",
         "--region-scales", "1", "--demos", "1", "--steps", "2", "--batch", "4", "--episodes", "1",
         "--train-args", "--points 64 --threads 1"]
VARYING = ("train_wall_s", "wall_s", "host")
"""What may differ between two runs of one cell: timings, and which machine ran it."""


HEAD = """
import sys, ray
ctx = ray.init(num_cpus=2, include_dashboard=False, _temp_dir=sys.argv[1])
print(ctx.address_info["gcs_address"].rsplit(":", 1)[1], flush=True)
sys.stdin.read()  # until the test closes our stdin
ray.shutdown()
"""
"""A Ray head node (its GCS and raylet) in a process of our own: closing its stdin shuts down
exactly the Ray processes it started, in about a second (`ray stop` would stop every Ray on
the machine; a terminated `ray start --block` takes some 40 s to drain here)."""


@contextmanager
def ray_head(env: dict[str, str]) -> Iterator[str]:
    """The head's address on loopback. Ray's token authentication stays on: `env` carries the
    token, for the head and the driver alike."""
    temp = tempfile.mkdtemp(prefix="rayh", dir="/tmp")  # short: Ray's socket paths must fit 107 bytes
    proc = subprocess.Popen([sys.executable, "-c", HEAD, temp], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                            stderr=subprocess.DEVNULL, text=True, env=env)
    try:
        assert proc.stdout is not None and proc.stdin is not None
        port = proc.stdout.readline().strip()
        if not port.isdigit():
            pytest.fail(f"the Ray head did not start (exit {proc.poll()}): {port!r}")
        yield f"127.0.0.1:{port}"
    finally:
        if proc.stdin is not None:
            proc.stdin.close()
        try:
            proc.wait(60)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        shutil.rmtree(temp, ignore_errors=True)


def run_script(results: Path, *extra: str, env: dict[str, str] | None = None) -> str:
    """The script as a user runs it, in a session of its own: if it overruns, its pool workers
    and their `sgdapp` children go with it rather than living on as orphans."""
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"), **(env or {})}
    proc = subprocess.Popen([sys.executable, str(SCRIPT), *CELLS, "--results", str(results), *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                            start_new_session=True)
    try:
        out, err = proc.communicate(timeout=800)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate()
        raise
    assert proc.returncode == 0, out + err
    assert "[fail]" not in out, out
    return out


def cells(results: Path) -> dict[str, dict]:
    """Each cell's JSON, without what legitimately varies; the checkpoint path relative to its
    results folder."""
    out = {}
    for path in sorted((results / "cells").rglob("*.json")):
        cell = json.loads(path.read_text())
        assert all(k in cell for k in VARYING)
        cell = {k: v for k, v in cell.items() if k not in VARYING}
        cell["checkpoint"] = str(Path(cell["checkpoint"]).relative_to(results))
        out[str(path.relative_to(results))] = cell
    return out


@pytest.mark.timeout(1800)
def test_two_cells_through_ray_write_what_the_local_pool_writes(tmp_path):
    t0 = time.perf_counter()
    run_script(tmp_path / "local", "--workers", "2")
    t_local = time.perf_counter() - t0
    env = {**os.environ, "RAY_AUTH_TOKEN": secrets.token_hex(32), "RAY_USAGE_STATS_ENABLED": "0"}
    with ray_head(env) as address:
        t0 = time.perf_counter()
        out = run_script(tmp_path / "ray", "--ray", address, env=env)
        t_ray = time.perf_counter() - t0
    local, remote = cells(tmp_path / "local"), cells(tmp_path / "ray")
    assert sorted(local) == ["cells/2x4_d1_points_64_threads_1/main/push_sgd_s0_k=1.json",
                             "cells/2x4_d1_points_64_threads_1/region/push_sgd_s0_k=1.json"]
    assert remote == local
    assert out.count("[done]") == 2 and f" on {socket.gethostname()}" in out  # reported by the Ray path
    assert (tmp_path / "ray" / "work" / "ckpt").is_dir()  # the Ray tasks trained their own checkpoint
    print(f"local pool {t_local:.0f} s, Ray {t_ray:.0f} s")
