"""`sgdapp mock-ur`: a mock UR controller on loopback, backed by the MuJoCo stand-in.

Real TCP servers for RTDE, the dashboard, the script ports and the Robotiq socket, so the UR5e
driver (ours, or a third-party client) can be run end to end without an arm.
"""

from __future__ import annotations

import argparse
import errno
import ipaddress
import json
import signal
import sys
import time
from pathlib import Path

from sgdapp.app.errors import CliError


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("mock-ur", help="run a mock UR5e controller (RTDE, dashboard, script, gripper)")
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default loopback only)")
    p.add_argument("--port-offset", type=int, default=0,
                   help="added to every port (30004 RTDE, 29999 dashboard, 30001-30003, 63352)")
    p.add_argument("--task", default="pick-place", help="stand-in task whose scene the arm works in")
    p.add_argument("--backend", choices=("sim", "kinematic"), default="sim",
                   help="sim: MuJoCo stand-in; kinematic: plain-numpy arm (no physics)")
    p.add_argument("--powered", action="store_true", help="start powered with brakes released")
    p.add_argument("--unlock-delay", type=float, default=5.0,
                   help="seconds after a protective stop before it may be unlocked (real: 5)")
    p.add_argument("--seconds", type=float, default=0.0, help="exit after this long (0: until Ctrl-C)")
    p.add_argument("--cb3", action="store_true",
                   help="answer as a CB3 controller (version 3.15, 125 Hz) instead of an e-Series (5.11, 500 Hz)")
    p.add_argument("--realtime", action="store_true",
                   help="ask for SCHED_FIFO 10 scheduling (a controller's cycle is hard real time; below the "
                        "servo process's 20; needs root or CAP_SYS_NICE, else a warning and normal scheduling)")
    p.add_argument("--fault-port", type=int, default=None,
                   help="open a loopback fault-injection port (protective_stop, drop_rtde, drop_gripper, ...: one "
                        "line each; see drivers/mock_ur/fault_port.py) for soaks against the mock in its own process")
    p.add_argument("--stats", type=Path, default=None,
                   help="write the mock's timing and its client's missed cycles as JSON here on exit (benchmarks)")
    p.set_defaults(func=cmd_mock_ur)


def _backend(args: argparse.Namespace):
    if args.backend == "kinematic":
        from sgdapp.drivers.mock_ur.backend import KinematicArm

        return KinematicArm(), None
    try:
        from sgdapp.sim.env import SimConfig, SimEnv
    except ImportError as exc:
        raise CliError(f"the MuJoCo stand-in is not available ({exc}); use --backend kinematic") from exc
    try:
        env = SimEnv(args.task, SimConfig(render=False))
    except ValueError as exc:
        raise CliError(str(exc)) from exc
    env.reset(0)
    return env.robot, env.kinematics.ik


def _bind_error(host: str, offset: int, exc: OSError) -> str:
    """One line saying why the ports could not be bound; IPv6 missing is not a port clash."""
    v6 = isinstance(ipaddress.ip_address(host), ipaddress.IPv6Address)
    if v6 and exc.errno in (errno.EAFNOSUPPORT, errno.EADDRNOTAVAIL, errno.EPROTONOSUPPORT):
        return f"cannot bind {host}: IPv6 is not supported on this machine ({exc.strerror}); use --host 127.0.0.1"
    return f"cannot bind the mock's ports on {host} (offset {offset}): {exc}; try --port-offset"


def _interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


def cmd_mock_ur(args: argparse.Namespace) -> int:
    from sgdapp.drivers.mock_ur.controller import MockConfig, MockPorts, MockURController

    try:
        addr = ipaddress.ip_address(args.host)
    except ValueError as exc:
        raise CliError(f"--host must be an IP address, got {args.host!r}") from exc
    if not addr.is_loopback:
        print(f"warning: binding {args.host}: the mock accepts robot commands from the network",
              file=sys.stderr)
    if not 0 <= args.port_offset <= 65535 - 63352:
        raise CliError("--port-offset must keep every port below 65536")
    if not args.unlock_delay >= 0:
        raise CliError("--unlock-delay must be >= 0")
    if args.stats is not None and not args.stats.parent.is_dir():
        raise CliError(f"--stats: folder {args.stats.parent} does not exist")
    backend, ik = _backend(args)
    ports = MockPorts().offset(args.port_offset)
    version = (3, 15, 7, 106331) if args.cb3 else MockConfig.version
    mock = MockURController(backend, MockConfig(host=args.host, ports=ports, powered=args.powered, version=version,
                                                protective_unlock_delay=args.unlock_delay), ik=ik)
    priority = ""
    if args.realtime:
        from sgdapp.drivers.realtime import PriorityRequest, raise_priority

        # Below a servo process's SCHED_FIFO 20: a controller is hardware of its own and never takes
        # a CPU from its client; above everything at normal priority.
        priority = raise_priority(PriorityRequest("fifo", fifo=10))
        if not priority.startswith("SCHED_FIFO"):
            print(f"warning: --realtime: no SCHED_FIFO here, running with {priority}", file=sys.stderr)
        # The control thread waits for the interpreter lock behind the RTDE, dashboard and gripper
        # threads; a short switch interval bounds that wait (5 ms by default, 2.5 cycles).
        sys.setswitchinterval(0.0005)
    # A terminate (SIGTERM, what test fixtures and benchmarks send) ends the mock as Ctrl-C does,
    # through the `finally` below that closes the servers and writes --stats.
    signal.signal(signal.SIGTERM, _interrupt)
    try:
        mock.start()
    except OSError as exc:
        raise CliError(_bind_error(args.host, args.port_offset, exc)) from exc
    faults = None
    if args.fault_port is not None:
        from sgdapp.drivers.mock_ur.fault_port import FaultPort

        try:
            faults = FaultPort(mock, "127.0.0.1", args.fault_port).start()  # loopback whatever --host says
        except OSError as exc:
            mock.close()
            raise CliError(f"cannot bind the fault port 127.0.0.1:{args.fault_port}: {exc}") from exc
    p = mock.ports
    print(f"mock UR controller on {args.host}: RTDE {p.rtde}, dashboard {p.dashboard}, "
          f"script {p.primary}/{p.secondary}/{p.realtime}, gripper {p.gripper} "
          f"(backend {args.backend}, task {args.task}, {mock.frequency:.0f} Hz"
          f"{', ' + priority if priority else ''}{f', faults {faults.port}' if faults else ''}); Ctrl-C to stop",
          flush=True)
    try:
        t_end = time.monotonic() + args.seconds if args.seconds > 0 else None
        while t_end is None or time.monotonic() < t_end:
            time.sleep(0.1)
    except KeyboardInterrupt:
        pass
    finally:
        if faults is not None:
            faults.close()
        mock.close()
        if mock.cycle_overruns:
            print(f"mock: {mock.cycle_overruns} control cycles overran", file=sys.stderr)
        if args.stats is not None:
            args.stats.write_text(json.dumps({**mock.stats(), "priority": priority or "normal"}, indent=1))
    return 0
