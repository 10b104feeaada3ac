"""How soon the mock's arm is at rest after a streaming client is SIGKILLed (issue 16, section 3).

    python benchmarks/stop_time.py [--runs 10] [--backend sim|kinematic|both] [--speed 0.3]
                                   [--probe auto|ur_rtde|ours]

The mock runs in its own process. A client process streams our control program's joint targets,
the base joint cruising at `--speed` rad/s, and is SIGKILLed. A receive client in this process
(ur_rtde's RTDEReceiveInterface when it is installed and port 30004 is free, else our own
RTDEClient) reads the state stream, and the time from the kill to the last sample with
max |qd| >= threshold is the time to rest, in controller time. The bound it is compared with is
the program's watchdog delay plus braking from the speed at the kill at its stopj deceleration.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import signal
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from sgdapp.drivers.mock_ur.controller import MockPorts

THRESHOLDS = (1e-3, 1e-6)  # rad/s
WINDOW = 0.45  # s of state read after the kill

CLIENT = r"""
import sys, numpy as np
from sgdapp.drivers.mock_ur.controller import MockPorts
from sgdapp.drivers.ur5e.robot import UR5eConfig, UR5eRobot
ports = MockPorts(*map(int, sys.argv[1:7]))
speed, sign = float(sys.argv[7]), float(sys.argv[8])
robot = UR5eRobot(UR5eConfig.for_ports(ports, power_on=True, use_gripper=False))
q = robot.state().q.copy()
v, i = 0.0, 0
while True:
    v = min(speed, v + 1.5 * 0.002)  # 1.5 rad/s^2 up to the cruise speed
    q[0] += sign * v * 0.002
    robot.servo_joints(q)
    robot.sync()
    i += 1
    if v >= speed and i % 50 == 0:
        print("cruising", flush=True)
"""


@dataclass(frozen=True)
class Trial:
    """One kill: the speed the arm had, when it was at rest, and the bound for it."""

    speed: float  # rad/s, fastest joint at the kill
    rest: dict[float, float]  # threshold -> s from the kill to rest (inf: not within the window)
    drift: float  # rad, largest joint motion after the arm was below the smallest threshold
    bound: float  # s, watchdog delay + speed / stopj deceleration


MOCK = r"""
import sys, time
from sgdapp.drivers.mock_ur.controller import MockConfig, MockPorts, MockURController
backend, rtde_port = sys.argv[1], int(sys.argv[2])
ik = None
if backend == "sim":
    from sgdapp.sim.env import SimConfig, SimEnv
    env = SimEnv("pick-place", SimConfig(render=False))
    env.reset(0)
    arm, ik = env.robot, env.kinematics.ik
else:
    from sgdapp.drivers.mock_ur.backend import KinematicArm
    arm = KinematicArm()
mock = MockURController(arm, MockConfig(ports=MockPorts(rtde_port, 0, 0, 0, 0, 0), powered=True), ik=ik)
mock.start()
p = mock.ports
print(p.rtde, p.dashboard, p.primary, p.secondary, p.realtime, p.gripper, flush=True)
sys.stdin.read()  # until the parent closes it
mock.close()
"""


Sample = tuple[float, np.ndarray, np.ndarray]  # controller timestamp, actual_q, actual_qd


class Probe:
    """A receive client: `read()` gives the state samples that arrived since the last call."""

    def __init__(self, kind: str, port: int) -> None:
        self.kind = kind
        self._read: Callable[[], Sample | None]
        if kind == "ur_rtde":
            import rtde_receive

            r = rtde_receive.RTDEReceiveInterface("127.0.0.1", 500.0, ["timestamp", "actual_q", "actual_qd"])
            self._close: Callable[[], None] = r.disconnect
            self._read = lambda: (r.getTimestamp(), np.array(r.getActualQ()), np.array(r.getActualQd()))
        else:
            from sgdapp.drivers.ur5e.rtde_client import RTDEClient, RTDEConfig

            c = RTDEClient(RTDEConfig(port=port))
            c.connect()
            c.start()
            self._close = c.close

            def read() -> Sample | None:
                st = c.wait_for_update(timeout=0.5)
                return st.timestamp, st.actual_q, st.actual_qd

            self._read = read
        self._last = -1.0
        self.offset = float("inf")  # smallest (arrival - controller timestamp) seen, s

    def sample(self) -> Sample:
        """The newest sample (waits for one newer than the last seen)."""
        while True:
            s = self._read()
            if s is not None and s[0] != self._last:
                self._last = s[0]
                self.offset = min(self.offset, time.monotonic() - s[0])
                return s
            time.sleep(0.0005)

    def controller_time(self, t_monotonic: float) -> float:
        """A moment of this process's clock in controller time, from the promptest sample since
        `offset` was reset (a busy machine delays some reads, never makes one early)."""
        return t_monotonic - self.offset

    def close(self) -> None:
        self._close()


def probe_kind(wanted: str) -> str:
    """ur_rtde needs port 30004 (it has no port argument); fall back to our client without it."""
    from sgdapp.drivers.mock_ur.controller import port_free

    if wanted in ("auto", "ur_rtde"):
        try:
            import rtde_receive  # noqa: F401

            if port_free(30004):
                return "ur_rtde"
        except ImportError:
            pass
        if wanted == "ur_rtde":
            raise SystemExit("ur_rtde is not installed or port 30004 is busy")
    return "ours"


def time_to_rest(samples: list[Sample], t_kill: float, threshold: float) -> float:
    """Seconds from the kill to the first sample after which every |qd| stays below threshold."""
    last_moving = t_kill
    for t, _q, qd in samples:
        if float(np.max(np.abs(qd))) >= threshold:
            last_moving = max(last_moving, t)
    after = [t for t, _q, _qd in samples if t > last_moving]
    return (after[0] - t_kill) if after else float("inf")


def drift_after_rest(samples: list[Sample], t_kill: float, threshold: float) -> float:
    """Largest joint motion between the first sample at rest and the end of the window."""
    t_rest = t_kill + time_to_rest(samples, t_kill, threshold)
    still = [q for t, q, _qd in samples if t >= t_rest]
    return float(np.max(np.abs(np.array(still) - still[0]))) if len(still) > 1 else 0.0


def trial(ports, probe: Probe, speed: float, sign: float, watchdog: float, decel: float) -> Trial:
    """Start a streaming client, SIGKILL it while it cruises, read the state until after rest."""
    args = [str(p) for p in (ports.rtde, ports.dashboard, ports.primary, ports.secondary, ports.realtime,
                             ports.gripper)]
    proc = subprocess.Popen([sys.executable, "-c", CLIENT, *args, str(speed), str(sign)],
                            stdout=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline() if proc.stdout else ""
        if line.strip() != "cruising":
            raise RuntimeError(f"streaming client did not start: {line!r}")
        probe.offset = float("inf")
        before = [probe.sample() for _ in range(50)]  # 100 ms of cruising
        t_kill_wall = time.monotonic()
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=5)
        samples: list[Sample] = []
        while not samples or samples[-1][0] - probe.controller_time(t_kill_wall) < WINDOW:
            samples.append(probe.sample())
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=5)
    t_kill = probe.controller_time(t_kill_wall)
    # The cruise speed: a starved client makes single cycles slower or faster on a perfect servo.
    v = float(np.median([np.max(np.abs(qd)) for _t, _q, qd in before[-25:]]))
    rest = {thr: time_to_rest(samples, t_kill, thr) for thr in THRESHOLDS}
    return Trial(speed=v, rest=rest, drift=drift_after_rest(samples, t_kill, min(THRESHOLDS)),
                 bound=watchdog + v / decel)


def _read_ports(mock: subprocess.Popen) -> MockPorts:
    """The bound ports, the mock's first all-numbers output line."""
    from sgdapp.drivers.mock_ur.controller import MockPorts

    for line in mock.stdout or ():
        words = line.split()
        if len(words) == 6 and all(w.isdigit() for w in words):
            return MockPorts(*map(int, words))
    raise SystemExit(f"the mock did not start (exit {mock.wait(timeout=10)})")


def run(backend: str, runs: int, speed: float, wanted_probe: str) -> tuple[str, list[Trial]]:
    """`runs` kills against one mock process of `backend`; returns the probe used and the trials."""
    from sgdapp.drivers.ur5e.urscript import ProgramConfig

    kind = probe_kind(wanted_probe)
    rtde_port = 30004 if kind == "ur_rtde" else 0
    # Its own process, as a real controller is: the mock's 500 Hz loop shares no GIL with clients.
    mock = subprocess.Popen([sys.executable, "-c", MOCK, backend, str(rtde_port)], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True)
    try:
        ports = _read_ports(mock)
        probe = Probe(kind, ports.rtde)
        cfg = ProgramConfig()
        try:
            trials = [trial(ports, probe, speed, (-1.0) ** i, cfg.watchdog, cfg.stop_deceleration)
                      for i in range(runs)]
        finally:
            probe.close()
    finally:
        if mock.stdin:
            mock.stdin.close()
        try:
            mock.wait(timeout=10)
        except subprocess.TimeoutExpired:
            mock.kill()
            mock.wait(timeout=5)
    return kind, trials


def _ms(values: list[float]) -> str:
    """p50 and max in ms; a trial not at rest within the window shows as '>450'."""

    def one(v: float) -> str:
        return f"{v * 1e3:7.1f}" if np.isfinite(v) else f"{'>' + format(WINDOW * 1e3, '.0f'):>7}"

    return f"{one(statistics.median_high(values))} {one(max(values))}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--backend", choices=("sim", "kinematic", "both"), default="both")
    ap.add_argument("--speed", type=float, default=0.3, help="base joint cruise speed, rad/s")
    ap.add_argument("--probe", choices=("auto", "ur_rtde", "ours"), default="auto")
    args = ap.parse_args(argv)
    from sgdapp.drivers.ur5e.urscript import ProgramConfig

    cfg = ProgramConfig()
    print(f"stop-time benchmark: {args.runs} SIGKILLs per backend at {args.speed:g} rad/s; watchdog "
          f"{cfg.watchdog * 1e3:.0f} ms, stopj deceleration {cfg.stop_deceleration:g} rad/s^2")
    head = (f"{'backend':>9} {'probe':>8} {'v rad/s':>8} {'<1e-3 p50':>9} {'max':>7} {'<1e-6 p50':>9} {'max':>7} "
            f"{'bound max':>9} {'drift rad':>9}")
    print(head)
    print("-" * len(head))
    backends = ("sim", "kinematic") if args.backend == "both" else (args.backend,)
    for backend in backends:
        kind, trials = run(backend, args.runs, args.speed, args.probe)
        print(f"{backend:>9} {kind:>8} {np.median([t.speed for t in trials]):8.3f} "
              f"{_ms([t.rest[1e-3] for t in trials])}   {_ms([t.rest[1e-6] for t in trials])} "
              f"{max(t.bound for t in trials) * 1e3:9.1f} {max(t.drift for t in trials):9.1e}")
    print("times in ms from the SIGKILL, controller time; bound = watchdog + v / deceleration;")
    print("drift = largest joint motion after |qd| < 1e-6 until 450 ms after the kill")
    with contextlib.suppress(OSError):
        print(f"load average at the end: {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs")
    return 0


if __name__ == "__main__":
    sys.exit(main())
