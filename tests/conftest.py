"""Test-wide settings: offscreen rendering before anything imports MuJoCo.

(Torch-using test modules set one torch thread themselves.)
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])


import random
import subprocess
import sys

import pytest


@pytest.fixture
def one_torch_thread():
    """Small tensors: one torch thread is faster, and far faster on a busy machine (test files
    that build models opt in with `pytestmark = pytest.mark.usefixtures("one_torch_thread")`)."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture
def start_mock_ur():
    """Start `sgdapp mock-ur` in its own process on a random port offset: `start(cwd, *args)` returns
    its ports (a MockPorts); every process started is stopped at the end of the test."""
    from sgdapp.drivers.mock_ur.controller import MockPorts

    procs: list[subprocess.Popen] = []

    def start(cwd, *args: str, seconds: int = 400) -> MockPorts:
        offset = random.randint(1000, 1990)
        env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
        proc = subprocess.Popen([sys.executable, "-m", "sgdapp.app.cli", "mock-ur", "--port-offset", str(offset),
                                 "--powered", "--seconds", str(seconds), *args], stdout=subprocess.PIPE,
                                stderr=subprocess.STDOUT, text=True, env=env, cwd=cwd)
        procs.append(proc)
        line = proc.stdout.readline()
        if "mock UR controller" not in line:
            pytest.fail(f"mock-ur did not start: {line}{proc.stdout.read() if proc.poll() is not None else ''}")
        return MockPorts().offset(offset)

    start.procs = procs  # a test may end its mock early (to read --stats)
    yield start
    for proc in procs:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
