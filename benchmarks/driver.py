"""Benchmark of the UR5e driver against the mock controller (run in another process).

    python benchmarks/driver.py [--seconds 5] [--runs 3] [--backend kinematic|sim]

For 500 Hz (e-Series version) and 125 Hz (CB3 version) it streams joint targets with
`servo_joints` + `sync()` and reports: the client loop period (p50, p99, max), missed cycles
(controller timestamps further apart than 1.5 periods as seen by the client), the latency from
sending a new target to the mock's servo command (both sides use CLOCK_MONOTONIC), and the
driver's CPU use (process CPU time over wall time, reader thread included). The mock runs in
its own process so the two do not share a GIL, as with a real controller.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import statistics
import sys
import time

import numpy as np


def _mock_process(version: tuple[int, int, int, int], backend: str, conn, seconds: float) -> None:
    from sgdapp.drivers.mock_ur.controller import MockConfig, MockPorts, MockURController

    ik = None
    if backend == "sim":
        from sgdapp.sim.env import SimConfig, SimEnv

        env = SimEnv("pick-place", SimConfig(render=False))
        env.reset(0)
        arm, ik = env.robot, env.kinematics.ik
    else:
        from sgdapp.drivers.mock_ur.backend import KinematicArm

        arm = KinematicArm()
    mock = MockURController(arm, MockConfig(ports=MockPorts.ephemeral(), powered=True, version=version),
                            ik=ik).start()
    conn.send(mock.ports)
    conn.recv()  # the client is done
    log = list(mock.program.servo_log) if mock.program else []
    conn.send((log, mock.cycle_overruns))
    mock.close()


def run_once(version: tuple[int, int, int, int], seconds: float, backend: str) -> dict[str, float]:
    from sgdapp.drivers.ur5e.robot import ControlProgramError, UR5eConfig, UR5eRobot

    parent, child = mp.Pipe()
    proc = mp.get_context("spawn").Process(target=_mock_process, args=(version, backend, child, seconds))
    proc.start()
    try:
        ports = parent.recv()
        freq = 500.0 if version[0] >= 5 else 125.0
        cfg = UR5eConfig.for_ports(ports, use_gripper=False)  # the program follows the controller rate
        with UR5eRobot(cfg) as robot:
            q0 = robot.state().q.copy()
            sent: dict[int, float] = {}
            periods, stamps = [], []
            cpu0, wall0 = time.process_time(), time.monotonic()
            last = time.monotonic()
            i = 0
            trips = 0
            while time.monotonic() - wall0 < seconds:
                q = q0.copy()
                q[0] += 0.2 * np.sin(2 * np.pi * 0.25 * i / freq)
                try:
                    robot.servo_joints(q)
                    sent[robot._seq] = time.monotonic()
                    st = robot.sync()
                except ControlProgramError:  # this process was starved past the watchdog
                    trips += 1
                    last = time.monotonic()
                    continue
                now = time.monotonic()
                periods.append(now - last)
                stamps.append(st.t)
                last = now
                i += 1
            cpu = (time.process_time() - cpu0) / (time.monotonic() - wall0)
        parent.send("done")
        servo_log, overruns = parent.recv()
    finally:
        proc.join(timeout=10)
        if proc.is_alive():
            proc.kill()
    lat = [t - sent[s] for s, t in servo_log if s in sent]
    period = 1.0 / freq
    gaps = np.diff(np.array(stamps))
    missed = int(np.sum(np.maximum(0, np.round(gaps / period) - 1)))
    p = np.array(periods[1:]) * 1e3
    lat_ms = np.array(lat) * 1e3
    return {"hz": freq, "cycles": len(p), "p50": float(np.percentile(p, 50)), "p99": float(np.percentile(p, 99)),
            "max": float(p.max()), "missed": missed, "missed_pct": 100.0 * missed / max(1, len(p) + missed),
            "lat_p50": float(np.percentile(lat_ms, 50)) if len(lat_ms) else float("nan"),
            "lat_p99": float(np.percentile(lat_ms, 99)) if len(lat_ms) else float("nan"),
            "cpu_pct": 100.0 * cpu, "mock_overruns": overruns, "wd_trips": trips}


def micro(n: int = 5000) -> list[tuple[str, float]]:
    """Per-call CPU time (us) of the pieces of one control cycle, in this process."""
    from sgdapp.drivers.mock_ur.backend import KinematicArm
    from sgdapp.drivers.mock_ur.controller import MockConfig, MockPorts, MockURController
    from sgdapp.drivers.motion import MotionStreamer, StreamerConfig
    from sgdapp.drivers.ur5e import rtde_protocol as rp
    from sgdapp.drivers.ur5e.rtde_client import STATE_OUTPUTS, ControllerState
    from sgdapp.drivers.ur5e.urscript import Registers

    regs = Registers()
    names = (*STATE_OUTPUTS, *regs.output_names())
    out = rp.Recipe(1, names, tuple(rp.OUTPUT_TYPES[k] for k in names))
    inp = rp.Recipe(1, tuple(regs.input_names()), tuple(rp.INPUT_TYPES[k] for k in regs.input_names()))
    mock = MockURController(KinematicArm(), MockConfig(ports=MockPorts.ephemeral(), powered=True))
    snapshot = mock._snapshot
    packet = rp.pack_data(out, snapshot)
    values = {k: (0.5 if t == "DOUBLE" else 1) for k, t in zip(inp.names, inp.types, strict=True)}
    streamer = MotionStreamer(StreamerConfig(), KinematicArm().state().tcp)

    def retarget(i: int) -> None:
        if i % 50 == 0:  # a new 10 Hz target every 50 cycles
            streamer.set_target(streamer.position[:3] + 0.01 * np.array([np.sin(i), np.cos(i), 0.0]))
        streamer.step()

    cases = [
        ("parse state package (driver)", lambda i: ControllerState.from_values(
            out.unpack(rp.PacketParser().feed(packet)[0].payload), 0.0)),
        ("pack input package (driver)", lambda i: rp.pack_data(inp, values)),
        ("Ruckig streamer step", retarget),
        ("mock cycle, kinematic arm, no client", lambda i: mock._cycle()),
    ]
    rows = []
    for name, fn in cases:
        t0 = time.process_time()
        for i in range(n):
            fn(i)
        rows.append((name, 1e6 * (time.process_time() - t0) / n))
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--backend", choices=("kinematic", "sim"), default="kinematic")
    args = ap.parse_args(argv)
    print("per-call CPU time, this process (us):")
    for name, us in micro():
        print(f"  {name:<40} {us:8.1f}")
    rows = []
    for version in ((5, 11, 1, 108318), (3, 15, 7, 106331)):
        results = [run_once(version, args.seconds, args.backend) for _ in range(args.runs)]
        med = {k: statistics.median(r[k] for r in results) for k in results[0]}
        rows.append(med)
    head = (f"{'rate':>6} {'cycles':>7} {'p50 ms':>7} {'p99 ms':>7} {'max ms':>7} {'missed':>7} "
            f"{'miss %':>7} {'lat p50':>8} {'lat p99':>8} {'cpu %':>6} {'mock ovr':>8} {'wd trips':>8}")
    print(f"driver benchmark: backend={args.backend}, {args.runs} runs x {args.seconds:g} s, median per column")
    print(head)
    print("-" * len(head))
    for r in rows:
        print(f"{r['hz']:>4.0f}Hz {r['cycles']:>7.0f} {r['p50']:>7.3f} {r['p99']:>7.3f} {r['max']:>7.2f} "
              f"{r['missed']:>7.0f} {r['missed_pct']:>7.2f} {r['lat_p50']:>8.3f} {r['lat_p99']:>8.3f} "
              f"{r['cpu_pct']:>6.1f} {r['mock_overruns']:>8.0f} {r['wd_trips']:>8.0f}")
    print("lat = new target sent -> mock servo command (ms); cpu = driver process CPU / wall;")
    print("mock ovr = cycles the mock lost to scheduling; wd trips = watchdog halts (client starved > 100 ms)")
    try:
        import os

        print(f"load average at the end: {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs")
    except OSError:
        pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
