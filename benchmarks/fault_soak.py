"""Fault soak of the deploy path (issue 16, section 2): faults during deployment lose nothing.

    python benchmarks/fault_soak.py --ckpt CKPT --episodes 100 --fault-rate 0.33 --seed 0 --out DIR
        [--max-steps 20] [--every-kind] [--kinds drop_rtde,...] [--unlock-delay 5] [--json FILE]
    python benchmarks/fault_soak.py summarise DIR/fault_soak.json    # the table, of a running soak too

`sgdapp mock-ur` runs in its own process (with its fault port); the deploy session runs in a
child process this script controls (`fault_soak.py child`), built the way `sgdapp deploy
--robot ur5e --camera sim --headless` builds it (the UR5e driver in its servo process, the
stand-in's camera mirroring the mock's arm, the click mask, every episode logged to DIR/log).
Episodes run back to back (go home, click the object, run `--max-steps` steps). A schedule drawn
from `--seed` faults about `--fault-rate` of them, at a random step, with one of:

    drop_rtde         the controller drops the RTDE connection           (mock fault port)
    protective_stop   the safety system stops the arm                    (mock fault port)
    program_stop      the program is stopped from the dashboard          (dashboard `stop`)
    gripper_fault     the Robotiq reports overcurrent (FLT 0x0E)          (mock fault port)
    camera_stall      the camera stops delivering frames, until the      (injector in the child)
                      first recovery attempt has refused
    nan_policy        the policy returns NaN                             (injector in the child)
    sigkill           the deploy process is SIGKILLed: alternately the app alone (its servo
                      process stops the arm) and its whole process group (the controller's
                      watchdog does)

The camera and policy injectors wrap the camera source and the network under the app's own
checks; nothing in the app knows of them. After each fault the soak checks:
- at rest: this process reads the mock's state stream itself (an RTDE connection the drops
  spare) and times the fault to the first sample after which every |qd| < 1e-3 rad/s until the
  recovery starts, against the bound for that fault (`BOUNDS`: the detection delay plus braking
  from the speed at the fault at the program's stopj deceleration, or the safety system's);
- every episode logged before the fault is byte-identical to when it was closed (sha256) and
  reads with mcap's own reader; the faulted one is in the index, closed, with its reason;
- the index stays valid (`Dataset.validate`: after a SIGKILL the cut file is the only problem,
  and none after `dataset repair`);
- the session recovers (`DeploySession.recover_from`, or a new session after a SIGKILL, which
  goes on recording into the same dataset) and its next episode runs, or it says in one line why
  not (a stalled camera is first asked to recover while still stalled: it must refuse clearly).
It prints a table per fault kind and exits 1 if any check failed.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import queue
import random
import signal
import subprocess
import sys
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from soak_support import free_offset, object_pixel

os.environ.setdefault("MUJOCO_GL", "egl")

KINDS = ("drop_rtde", "protective_stop", "program_stop", "gripper_fault", "camera_stall", "nan_policy", "sigkill")
REST_QD = 1e-3  # rad/s: at rest below this on every joint
WATCHDOG = 0.1  # s, the control program's (the driver's default)
STOP_DECEL = 15.0  # rad/s^2, the program's stopj deceleration (ProgramConfig.stop_deceleration)
SAFETY_DECEL = 20.0  # rad/s^2, the mock's protective-stop braking (MockConfig.protective_decel)
GRIPPER_POLL = 0.1  # s allowed for the gripper poller to see FLT (it reads it every 40 ms)
CAMERA_TIMEOUT = 2.0  # s, RigEnv's camera deadline
MARGIN = 0.05  # s: the controller's side (a few cycles, the observer's clock)
APP_MARGIN = 0.15  # s: where the app must notice the fault itself (a loaded machine's scheduling)
PREFIX = "@@ "  # the child's protocol lines on stdout
INJECT_DELAY = 0.06  # s after the faulted step began: its motion is under way (the servo process runs it)


def bound(kind: str, v: float) -> float:
    """The stated bound for `kind`, from joint speed `v` (rad/s) at the fault, in seconds."""
    brake = v / STOP_DECEL
    if kind == "protective_stop":
        return v / SAFETY_DECEL + MARGIN
    if kind == "program_stop":
        return brake + MARGIN
    if kind in ("drop_rtde", "sigkill"):
        return WATCHDOG + brake + MARGIN
    if kind == "gripper_fault":
        return GRIPPER_POLL + brake + APP_MARGIN
    if kind == "camera_stall":
        return CAMERA_TIMEOUT + brake + APP_MARGIN
    if kind == "nan_policy":
        return brake + APP_MARGIN
    raise ValueError(kind)


BOUNDS = {
    "drop_rtde": "watchdog 100 ms + v/15 + 50 ms",
    "protective_stop": "v/20 + 50 ms",
    "program_stop": "v/15 + 50 ms",
    "gripper_fault": "FLT seen 100 ms + v/15 + 150 ms",
    "camera_stall": "camera timeout 2 s + v/15 + 150 ms",
    "nan_policy": "v/15 + 150 ms (from the NaN chunk)",
    "sigkill": "watchdog 100 ms + v/15 + 50 ms",
}


# -- the schedule -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class Planned:
    episode: int
    kind: str
    at_step: int


def schedule(seed: int, episodes: int, rate: float, max_steps: int, kinds: tuple[str, ...] = KINDS,
             every_kind: bool = False) -> list[Planned | None]:
    """Which episodes get which fault at which step, from `seed` alone. With `every_kind`, the
    first episodes take every kind once (in a seeded order); the rest are faulted at `rate`."""
    rng = random.Random(seed)
    plan: list[Planned | None] = []
    order = list(kinds)
    rng.shuffle(order)
    lo, hi = min(3, max_steps - 1), max(min(3, max_steps - 1), max_steps - 3)
    for i in range(episodes):
        faulted = rng.random() < rate
        kind = rng.choice(kinds)
        at = rng.randint(lo, hi)
        if every_kind and order:  # the first episodes take every kind once
            faulted, kind = True, order.pop(0)
        plan.append(Planned(i, kind, at) if faulted else None)
    return plan


# -- the deploy child -------------------------------------------------------------------------------
class Injectors:
    """The child's fault switches, set by the soak through its stdin."""

    def __init__(self) -> None:
        self.stall = threading.Event()
        self.resume = threading.Event()
        self.nan = threading.Event()
        self.stalled_at: float | None = None  # monotonic: the first read that stalled
        self.nan_at: float | None = None  # monotonic: when the NaN chunk was returned

    def clear(self) -> None:
        self.stalled_at = self.nan_at = None


class StallingCamera:
    """The rig's camera source; once `stall` is set a read blocks until `resume` (a camera that
    stops delivering, under the app's TimedCamera)."""

    def __init__(self, camera: Any, inj: Injectors) -> None:
        self.camera, self.inj = camera, inj

    @property
    def info(self) -> Any:
        return self.camera.info

    def read(self) -> Any:
        if self.inj.stall.is_set():
            if self.inj.stalled_at is None:
                self.inj.stalled_at = time.monotonic()
            self.inj.resume.wait()
            self.inj.stall.clear()
        return self.camera.read()

    def release(self) -> None:
        fn = getattr(self.camera, "release", None)
        if fn is not None:
            fn()

    def close(self) -> None:
        self.camera.close()


class NaNPolicy:
    """The network (sgdapp.policy's Policy: arrays in, arrays out); once armed, its next chunk is NaN."""

    def __init__(self, policy: Any, inj: Injectors) -> None:
        self.policy, self.inj = policy, inj

    def __getattr__(self, name: str) -> Any:
        return getattr(self.policy, name)

    def reset(self) -> None:
        self.policy.reset()

    def act(self, obs: Any) -> Any:
        chunk = np.asarray(self.policy.act(obs), dtype=np.float64)
        if self.inj.nan.is_set():
            self.inj.nan.clear()
            self.inj.nan_at = time.monotonic()
            return np.full_like(chunk, np.nan)
        return chunk


def _emit(lock: threading.Lock, **msg: Any) -> None:
    with lock:
        sys.stdout.write(PREFIX + json.dumps(msg) + "\n")
        sys.stdout.flush()


def _one_line(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}".replace("\n", " ")


def child_main(args: argparse.Namespace) -> int:
    """One deploy session, commanded line by line on stdin (JSON), answering on stdout."""
    import logging

    from sgdapp.app.deploy_session import DeployOptions, DeploySession
    from sgdapp.app.hardware import RigSpec, build_rig
    from sgdapp.app.rollout import load_policy
    from sgdapp.drivers.mock_ur.controller import MockPorts
    from sgdapp.policy.perception.segment import ClickPoint

    logging.basicConfig(level=logging.WARNING, stream=sys.stderr)
    out = threading.Lock()
    inj = Injectors()
    policy = load_policy(str(args.ckpt))
    policy.policy = NaNPolicy(policy.policy, inj)
    rig = build_rig(RigSpec(robot="ur5e", camera="sim", task=args.task, width=args.width, height=args.height,
                            ports=MockPorts().offset(args.port_offset), realtime=False))
    rig.camera = StallingCamera(rig.camera, inj)
    session = DeploySession(rig, policy, DeployOptions(task=args.task, checkpoint=str(args.ckpt), mask="click",
                                                       max_steps=args.max_steps, log_dir=args.log, seed=0))
    commands: queue.Queue[dict[str, Any]] = queue.Queue()

    def read_stdin() -> None:
        for line in sys.stdin:
            try:
                msg = json.loads(line)
            except json.JSONDecodeError:
                continue
            cmd = msg.get("cmd")
            if cmd == "stall_camera":
                inj.resume.clear()
                inj.stall.set()
            elif cmd == "resume_camera":
                inj.resume.set()
            elif cmd == "nan":
                inj.nan.set()
            else:
                commands.put(msg)
        commands.put({"cmd": "quit"})

    threading.Thread(target=read_stdin, name="soak-stdin", daemon=True).start()
    _emit(out, event="ready", pid=os.getpid())
    try:
        while True:
            msg = commands.get()
            if msg["cmd"] == "quit":
                break
            if msg["cmd"] == "recover":
                try:
                    done = session.recover_from(session.last_fault)
                    session.last_fault = None
                    _emit(out, event="recovered", ok=True, message=done)
                except Exception as exc:
                    _emit(out, event="recovered", ok=False, message=_one_line(exc))
                continue
            # an episode: go home, click the object, run, report
            inj.clear()
            at = msg.get("at")
            try:
                session._handle("prepare", int(msg["seed"]))
                snap = session.snapshot
                x, y = object_pixel(snap.obs)
                labels = session.segment(snap.obs, [ClickPoint(float(x), float(y), positive=True, obj=1)])
            except Exception as exc:
                session.last_fault = exc
                rig.robot.stop()
                _emit(out, event="episode", steps=0, error=f"prepare: {_one_line(exc)}", fault=type(exc).__name__,
                      logged=None, prepared=False)
                continue
            stop_watch = threading.Event()

            def watch(at: int | None = at, stop_watch: threading.Event = stop_watch) -> None:
                while at is not None and not stop_watch.wait(0.002):
                    s = session.snapshot
                    if s.mode == "running" and s.step >= at:
                        _emit(out, event="reached", step=s.step)
                        return

            w = threading.Thread(target=watch, daemon=True)
            w.start()
            session._handle("run", labels)
            stop_watch.set()
            snap = session.snapshot
            r = snap.result
            _emit(out, event="episode", steps=r.steps if r else 0, error=(r.error if r else snap.message),
                  fault=type(r.fault).__name__ if r is not None and r.fault is not None else None,
                  logged=str(snap.logged[-1]) if snap.logged else None, prepared=True,
                  nan_at=inj.nan_at, stalled_at=inj.stalled_at)
    finally:
        session.close()
        rig.close()
    return 0


# -- the soak's side --------------------------------------------------------------------------------
class Observer:
    """The mock's state stream, read by this process on an RTDE connection of its own.

    Samples are timed by the controller's clock (its timestamps: one period per cycle, the mock
    running at real-time priority as a controller's cycle is hard real time), so a read of this
    process delayed by the machine's load does not make a stop look slower. A moment of this
    machine's monotonic clock (which the deploy child's fault times share) is put on the
    controller's clock by the promptest sample of the 2 s before it: a sample never arrives
    before it was sent. The reading thread asks for SCHED_FIFO 5 (below the mock's 10 and the
    servo process's 20) and reads the socket itself: a starved reader would make the mock skip
    packages to it (`gap_s` in the records says how long the longest hole after a fault was).
    """

    def __init__(self, port: int) -> None:
        from sgdapp.drivers.ur5e.rtde_client import RTDEClient, RTDEConfig

        self.client = RTDEClient(RTDEConfig(port=port, stream_timeout=5.0, reader_thread=False))
        self.client.connect()
        self.client.start()
        self.local_port = self.client.local_port
        self.samples: list[tuple[float, float, float]] = []  # (arrival, controller time, max |qd|)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self.error: str | None = None
        self.priority = ""
        self._thread = threading.Thread(target=self._run, name="observer", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        from sgdapp.drivers.realtime import PriorityRequest, raise_priority

        self.priority = raise_priority(PriorityRequest("fifo", fifo=5))
        last = -1.0
        try:
            while not self._stop.is_set():
                st = self.client.wait_for_update(timeout=2.0)
                if st.timestamp == last:
                    continue
                last = st.timestamp
                with self._lock:
                    self.samples.append((st.received, st.timestamp, float(np.max(np.abs(st.actual_qd)))))
                    if len(self.samples) > 200_000:
                        del self.samples[:100_000]
        except Exception as exc:  # reported with the results: the observer must see every fault
            if not self._stop.is_set():
                self.error = _one_line(exc)

    def ctrl(self, t: float) -> float:
        """Monotonic moment `t` on the controller's clock."""
        with self._lock:
            recent = ([arr - ts for arr, ts, _ in self.samples[-2000:] if t - 2.0 <= arr <= t]
                      or [arr - ts for arr, ts, _ in self.samples[-2000:]])
        if not recent:
            raise RuntimeError("the observer has seen no state")
        return t - min(recent)

    def _window(self, t0: float, t1: float) -> list[tuple[float, float]]:
        """(controller time, max |qd|) of the samples between controller times t0 and t1."""
        with self._lock:
            return [(ts, v) for _, ts, v in self.samples if t0 <= ts <= t1]

    def speed(self, t: float, window: float = 0.05) -> float:
        """The fastest joint's speed just before monotonic `t` (median over `window`)."""
        c = self.ctrl(t)
        v = [s for _, s in self._window(c - window, c)]
        return float(np.median(v)) if v else 0.0

    def time_to_rest(self, t_fault: float, t_end: float) -> tuple[float, float]:
        """Seconds from `t_fault` to the first sample after which every |qd| < REST_QD until
        `t_end` (both monotonic; measured on the controller's clock), and the longest hole
        between samples up to then (the stop time is an upper bound by at most that much)."""
        c0 = self.ctrl(t_fault)
        window = self._window(c0, c0 + (t_end - t_fault))
        before = self._window(c0 - 0.05, c0)
        if before and before[-1][1] < REST_QD and window and all(v < REST_QD for _, v in window):
            # At rest at the fault and in every sample after it: 0, whatever hole followed.
            times = [before[-1][0]] + [ts for ts, _ in window]
            return 0.0, float(np.max(np.diff(times)))
        last_moving = c0
        for ts, v in window:
            if v >= REST_QD:
                last_moving = ts
        after = [ts for ts, _ in window if ts > last_moving]
        if not after:
            return float("inf"), float("inf")
        times = [c0] + [ts for ts, _ in window if ts <= after[0]]
        return after[0] - c0, float(np.max(np.diff(times))) if len(times) > 1 else 0.0

    def trace(self, t_fault: float, seconds: float = 0.6, every: float = 0.02) -> list[tuple[float, float]]:
        """(s after the fault, max |qd|) every `every` s for `seconds`: what the arm did."""
        c0 = self.ctrl(t_fault)
        out: list[tuple[float, float]] = []
        for ts, v in self._window(c0, c0 + seconds):
            if not out or ts - c0 - out[-1][0] >= every:
                out.append((round(ts - c0, 4), round(v, 6)))
        return out

    def close(self) -> None:
        self._stop.set()
        self.client.close()


class Child:
    """The deploy session's process: JSON lines in, `PREFIX` lines out."""

    def __init__(self, cfg: SoakConfig, offset: int, log: Path, stderr: Any) -> None:
        cmd = [sys.executable, str(Path(__file__).resolve()), "child", "--ckpt", str(cfg.ckpt), "--port-offset",
               str(offset), "--log", str(log), "--max-steps", str(cfg.max_steps), "--width", str(cfg.width),
               "--height", str(cfg.height), "--task", cfg.task]
        self.proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=stderr, text=True,
                                     start_new_session=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
        self.events: queue.Queue[dict[str, Any] | None] = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()
        ready = self.wait("ready", timeout=600.0)  # minutes on a loaded machine (torch, MuJoCo, the servo process)
        if ready is None:
            if self.proc.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(30)
            raise RuntimeError(f"the deploy session did not start (exit {self.proc.poll()}); see deploy.log")

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            if line.startswith(PREFIX):
                with contextlib.suppress(json.JSONDecodeError):
                    self.events.put(json.loads(line[len(PREFIX):]))
        self.events.put(None)

    def send(self, **msg: Any) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.write(json.dumps(msg) + "\n")
        self.proc.stdin.flush()

    def wait(self, *events: str, timeout: float = 120.0) -> dict[str, Any] | None:
        """The next of `events` (None: the child ended or `timeout` passed)."""
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            try:
                ev = self.events.get(timeout=left)
            except queue.Empty:
                return None
            if ev is None:
                return None
            if ev.get("event") in events:
                return ev

    def kill(self, group: bool) -> None:
        if group:
            os.killpg(self.proc.pid, signal.SIGKILL)
        else:
            os.kill(self.proc.pid, signal.SIGKILL)
        self.proc.wait(30)

    def close(self) -> None:
        if self.proc.poll() is None:
            with contextlib.suppress(OSError, ValueError):
                self.send(cmd="quit")
                assert self.proc.stdin is not None
                self.proc.stdin.close()
            try:
                self.proc.wait(60)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(10)


@dataclass(frozen=True)
class SoakConfig:
    ckpt: Path
    out: Path
    episodes: int = 100
    fault_rate: float = 0.33
    seed: int = 0
    max_steps: int = 20
    every_kind: bool = False
    kinds: tuple[str, ...] = KINDS
    unlock_delay: float = 5.0
    mock_realtime: bool = True
    width: int = 96
    height: int = 72
    task: str = "pick-place"


@dataclass
class FaultRecord:
    episode: int
    kind: str
    at_step: int
    injected: bool = False
    speed: float = 0.0  # rad/s, fastest joint at the fault
    inject_s: float = 0.0  # s from sending the fault to its acknowledgement (the stop is timed from then)
    gap_s: float = 0.0  # the longest hole in the observer's samples between the fault and rest
    stop_s: float = float("inf")
    bound_s: float = 0.0
    at_rest: bool = False
    episode_error: str = ""
    earlier: int = 0  # episodes logged before the fault
    earlier_intact: bool = False
    faulted_logged: bool = False  # the faulted episode in the index, closed, with its reason
    index_valid: bool = False
    recovered: bool = False
    reason: str = ""  # what recovery said (done, or why not)
    clear_refusal: str = ""  # camera: what recovery said while still stalled
    next_ok: bool | None = None  # the next episode ran cleanly (None: there was none)
    trace: list[tuple[float, float]] = field(default_factory=list)  # (s after the fault, max |qd|)
    problems: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return (self.injected and self.at_rest and self.earlier_intact and self.faulted_logged and self.index_valid
                and self.recovered and self.next_ok is not False and not self.problems)


def start_mock(cfg: SoakConfig, offset: int, log: Any) -> tuple[subprocess.Popen, int, str]:
    cmd = [sys.executable, "-m", "sgdapp.app.cli", "mock-ur", "--powered", "--task", cfg.task, "--port-offset",
           str(offset), "--fault-port", "0", "--unlock-delay", str(cfg.unlock_delay), "--seconds", "86400"]
    if cfg.mock_realtime:
        cmd.append("--realtime")  # a controller's cycle is hard real time (SCHED_FIFO where allowed)
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=log, text=True)
    assert proc.stdout is not None
    line = proc.stdout.readline()
    if "mock UR controller" not in line or "faults " not in line:
        raise RuntimeError(f"mock-ur did not start: {line}")
    fault_port = int(line.split("faults ")[1].split(")")[0].split(",")[0])
    threading.Thread(target=lambda: [None for _ in proc.stdout], daemon=True).start()  # type: ignore[union-attr]
    return proc, fault_port, line.strip()


def _index(log: Path) -> dict[str, str]:
    from sgdapp.recorder.dataset import INDEX_NAME, Dataset

    if not (log / INDEX_NAME).exists():
        return {}
    return {e.file: e.sha256 for e in Dataset.open(log).entries}


def _mcap_reads(path: Path) -> bool:
    """mcap's own reader (not ours) gets the summary and every message of the file."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        n = sum(1 for _ in reader.iter_messages())
    return summary is not None and summary.statistics is not None and n == summary.statistics.message_count


def check_dataset(log: Path, known: dict[str, str], rec: FaultRecord, killed: bool) -> None:
    """Earlier episodes byte-identical and readable; the index valid (repairing after a kill)."""
    from sgdapp.recorder.dataset import Dataset, sha256_of

    try:
        ds = Dataset.open(log)
        intact = True
        for name, digest in known.items():
            path = log / name
            if not path.is_file() or sha256_of(path) != digest or not _mcap_reads(path):
                intact = False
                rec.problems.append(f"earlier episode {name} changed or unreadable")
        rec.earlier_intact = intact
        problems = ds.validate()
        if killed:
            cut = [p for p in problems if "not in the index" in p.message]
            other = [p for p in problems if "not in the index" not in p.message]
            if other or len(cut) > 1:
                rec.problems.append(f"after the kill: {[(p.file, p.message) for p in problems]}")
            with ds.lock():
                ds.repair()  # what `sgdapp dataset repair` does
            ds = Dataset.open(log)
            problems = ds.validate()
            rec.faulted_logged = len(cut) == 1 and any(e.file == cut[0].file and not e.complete for e in ds.entries)
        else:
            new = [e for e in ds.entries if e.file not in known]
            rec.faulted_logged = len(new) == 1 and new[0].complete and bool(new[0].note)
        rec.index_valid = not problems
        if problems:
            rec.problems.append(f"index: {[(p.file, p.message) for p in problems]}")
    except Exception as exc:
        rec.problems.append(f"dataset check failed: {_one_line(exc)}")


def inject(kind: str, child: Child, fault_port: int, dashboard_port: int, observer: Observer, kills: int) -> None:
    from sgdapp.drivers.mock_ur.fault_port import inject as port_inject
    from sgdapp.drivers.ur5e.dashboard import DashboardClient, DashboardConfig

    def port(line: str) -> None:
        reply = port_inject(fault_port, line)
        if reply != "ok":
            raise RuntimeError(f"fault port: {reply}")

    if kind == "drop_rtde":
        port(f"drop_rtde keep {observer.local_port}")
    elif kind == "protective_stop":
        port("protective_stop")
    elif kind == "gripper_fault":
        port("gripper_fault 0x0E")
    elif kind == "program_stop":
        with DashboardClient(DashboardConfig(port=dashboard_port)) as dash:
            dash.stop()
    elif kind == "camera_stall":
        child.send(cmd="stall_camera")
    elif kind == "nan_policy":
        child.send(cmd="nan")
    elif kind == "sigkill":
        child.kill(group=kills % 2 == 1)
    else:
        raise ValueError(kind)


def run_soak(cfg: SoakConfig, progress: Path | None = None) -> dict[str, Any]:
    """The soak; with `progress`, its results so far are written there after every episode (an
    interrupted soak, Ctrl-C or SIGTERM, still ends with what it measured)."""
    from sgdapp.drivers.mock_ur.controller import MockPorts

    cfg.out.mkdir(parents=True, exist_ok=True)
    log = cfg.out / "log"
    if log.exists() and any(log.iterdir()):
        raise SystemExit(f"{log} already holds a dataset: choose a new --out")
    plan = schedule(cfg.seed, cfg.episodes, cfg.fault_rate, cfg.max_steps, cfg.kinds, cfg.every_kind)
    offset = free_offset()
    ports = MockPorts().offset(offset)
    mock_log = open(cfg.out / "mock.log", "w")  # noqa: SIM115  (open for the whole soak)
    child_log = open(cfg.out / "deploy.log", "w")  # noqa: SIM115
    mock, fault_port, mock_line = start_mock(cfg, offset, mock_log)
    observer = Observer(ports.rtde)
    load = [os.getloadavg()[0]]
    t0 = time.monotonic()
    records: list[FaultRecord] = []
    clean = {"episodes": 0, "errors": [], "steps": 0}
    known: dict[str, str] = {}
    child: Child | None = None
    kills = 0
    start_failures: list[str] = []

    def start_child() -> Child:
        """A new deploy session; one retry, counted (a session that cannot start is the soak's end)."""
        try:
            return Child(cfg, offset, log, child_log)
        except RuntimeError as exc:
            start_failures.append(str(exc))
            return Child(cfg, offset, log, child_log)

    pending_next: FaultRecord | None = None
    run = 0

    def result(final: bool) -> dict[str, Any]:
        from sgdapp.recorder.dataset import INDEX_NAME, Dataset

        ds = Dataset.open(log) if (log / INDEX_NAME).exists() else None
        problems = [(p.file, p.message) for p in ds.validate()] if ds is not None and final else []
        out = {"config": {**asdict(cfg), "ckpt": str(cfg.ckpt), "out": str(cfg.out)}, "finished": final,
               "episodes_run": run, "faults": [{**asdict(r), "ok": r.ok} for r in records], "clean": clean,
               "wall_s": time.monotonic() - t0, "load": [*load, os.getloadavg()[0]], "cpus": os.cpu_count(),
               "mock": mock_line, "observer_priority": observer.priority, "session_start_failures": start_failures,
               "dataset": {"episodes": len(ds.entries) if ds else 0,
                           "complete": sum(e.complete for e in ds.entries) if ds else 0,
                           "problems": problems, "validated": final}}
        if progress is not None:
            progress.write_text(json.dumps(out, indent=1, default=str))
        return out

    try:
        for i, p in enumerate(plan):
            if i:
                result(False)
            run = i
            if child is None:
                child = start_child()
            print(f"episode {i + 1}/{cfg.episodes}: {p.kind + ' at step ' + str(p.at_step) if p else 'no fault'}",
                  flush=True)
            child.send(cmd="episode", seed=1000 + i, at=p.at_step if p else None)
            if p is None:
                ev = child.wait("episode", timeout=300.0)
                if ev is None:
                    raise RuntimeError(f"episode {i}: the deploy session hung or died (exit {child.proc.poll()})")
                clean["episodes"] += 1
                clean["steps"] += int(ev["steps"])
                if ev["error"]:
                    clean["errors"].append(f"episode {i}: {ev['error']}")
                if pending_next is not None:
                    pending_next.next_ok = not ev["error"] and ev["steps"] == cfg.max_steps
                    pending_next = None
                known = _index(log)
                continue
            rec = FaultRecord(i, p.kind, p.at_step, earlier=len(known))
            records.append(rec)
            reached = child.wait("reached", "episode", timeout=300.0)
            if reached is None or reached["event"] == "episode":
                rec.problems.append(f"the episode ended before step {p.at_step}: "
                                    f"{reached['error'] if reached else 'the session hung or died'}")
                if pending_next is not None:
                    pending_next.next_ok = False
                    pending_next = None
                known = _index(log)
                continue
            if pending_next is not None:  # the episode after a fault ran until this one's fault
                pending_next.next_ok = True
                pending_next = None
            time.sleep(INJECT_DELAY)
            t_sent = time.monotonic()
            inject(p.kind, child, fault_port, ports.dashboard, observer, kills)
            # The fault took effect by the time the mock answered; the request's own latency (a starved
            # mock's dashboard thread) is kept apart, not charged to the stop. A kill takes effect when
            # sent (the wait that follows is for reaping the process).
            t_fault = t_sent if p.kind == "sigkill" else time.monotonic()
            rec.inject_s = t_fault - t_sent
            rec.speed = max(observer.speed(t_sent), observer.speed(t_fault))
            rec.injected = True
            killed = p.kind == "sigkill"
            ev = None
            if killed:
                kills += 1
                child = None
            else:
                ev = child.wait("episode", timeout=300.0)
                if ev is None:
                    rec.problems.append("the session hung or died after the fault")
                    child.kill(group=True)
                    child = None
                else:
                    rec.episode_error = ev["error"] or ""
                    if not ev["error"]:
                        rec.problems.append("the episode ended without an error: the fault went unnoticed")
                    t_app = ev.get("nan_at") if p.kind == "nan_policy" else (
                        ev.get("stalled_at") if p.kind == "camera_stall" else None)
                    if t_app is not None:
                        t_fault = float(t_app)  # the fault itself happened in the app, here
                        rec.speed = observer.speed(t_fault)
                        rec.inject_s = 0.0
                    elif p.kind in ("nan_policy", "camera_stall"):
                        rec.problems.append("the injector never fired")
            rec.bound_s = bound(p.kind, rec.speed)
            # Watch the arm past the bound before anything moves it again (recovery, the next episode).
            time.sleep(max(0.0, t_fault + rec.bound_s + 0.5 - time.monotonic()))
            try:
                rec.stop_s, rec.gap_s = observer.time_to_rest(t_fault, time.monotonic())
            except RuntimeError as exc:
                rec.problems.append(str(exc))
            rec.at_rest = rec.stop_s <= rec.bound_s
            rec.trace = observer.trace(t_fault, seconds=max(0.6, min(rec.stop_s, 5.0) + 0.2))  # past the rest
            check_dataset(log, known, rec, killed)
            if child is not None and ev is not None:
                if p.kind == "camera_stall":
                    child.send(cmd="recover")  # the camera is still stalled: recovery must say so
                    r = child.wait("recovered", timeout=60.0)
                    rec.clear_refusal = r["message"] if r and not r["ok"] else ""
                    if not rec.clear_refusal:
                        rec.problems.append(f"recovery while the camera was stalled did not refuse: {r}")
                    child.send(cmd="resume_camera")  # the camera comes back
                child.send(cmd="recover")
                r = child.wait("recovered", timeout=120.0)
                rec.recovered = bool(r and r["ok"])
                rec.reason = (r or {}).get("message", "no answer")
                if not rec.recovered:  # said why not: a new session takes over
                    child.close()
                    child = None
            elif killed:
                try:
                    child = start_child()  # a new session, the same dataset
                    rec.recovered, rec.reason = True, "new session on the same dataset"
                except RuntimeError as exc:
                    rec.reason = str(exc)
            pending_next = rec
            known = _index(log)
            trouble = "; " + "; ".join(rec.problems) if rec.problems else ""
            print(f"  {p.kind}: {rec.episode_error or '(process killed)'}; rest {rec.stop_s * 1e3:.0f} ms "
                  f"(bound {rec.bound_s * 1e3:.0f}); {rec.reason}{trouble}", flush=True)
        run = len(plan)
    except KeyboardInterrupt:
        print(f"interrupted after {run} of {len(plan)} episodes", flush=True)
        if records and records[-1].episode == run:
            records.pop()  # the fault being handled when interrupted: not measured to the end
    finally:
        if child is not None:
            child.close()
        observer.close()
        mock.terminate()
        try:
            mock.wait(20)
        except subprocess.TimeoutExpired:
            mock.kill()
        mock_log.close()
        child_log.close()
    if observer.error:
        for rec in records:
            rec.problems.append(f"observer: {observer.error}")
    return result(True)


def summarise(result: dict[str, Any]) -> tuple[list[str], bool]:
    """The table's lines, and whether every assertion held."""
    faults = result["faults"]
    lines = [f"{'fault':<16} {'n':>3} {'v med':>6} {'at rest':>8} {'worst stop':>11} {'bound':>8} {'earlier ok':>11} "
             f"{'index ok':>9} {'recovered':>10} {'next ok':>8}",
             "-" * 99]
    ok = True
    for kind in result["config"]["kinds"]:
        rs = [r for r in faults if r["kind"] == kind]
        if not rs:
            continue
        worst = max(rs, key=lambda r: r["stop_s"] - r["bound_s"])
        nexts = [r for r in rs if r["next_ok"] is not None]
        v_med = float(np.median([r["speed"] for r in rs]))
        lines.append(f"{kind:<16} {len(rs):>3} {v_med:>6.2f} {sum(r['at_rest'] for r in rs):>4}/{len(rs):<3} "
                     f"{worst['stop_s'] * 1e3:>8.0f} ms {worst['bound_s'] * 1e3:>5.0f} ms "
                     f"{sum(r['earlier_intact'] for r in rs):>7}/{len(rs):<3} "
                     f"{sum(r['index_valid'] for r in rs):>5}/{len(rs):<3} "
                     f"{sum(r['recovered'] for r in rs):>6}/{len(rs):<3} "
                     f"{sum(bool(r['next_ok']) for r in nexts):>4}/{len(nexts):<3}")
        ok = ok and all(r["ok"] for r in rs)
    clean = result["clean"]
    ds = result["dataset"]
    lines.append("")
    if not result.get("finished", True):
        lines.append(f"PARTIAL: {result['episodes_run']} of {result['config']['episodes']} episodes run; the final "
                     "dataset validation did not run")
    lines.append(f"{len(faults)} faults in {len(faults) + clean['episodes']} episodes; {clean['episodes']} without a "
                 f"fault ({clean['steps']} steps), {len(clean['errors'])} of them ended on an error"
                 f"{': ' + '; '.join(clean['errors'][:5]) if clean['errors'] else ''}")
    lines.append(f"dataset: {ds['episodes']} episodes, {ds['complete']} complete, validate: "
                 f"{ds['problems'] or 'no problems'}")
    if result.get("session_start_failures"):
        lines.append(f"deploy sessions that failed to start (retried): {result['session_start_failures']}")
    lines.append(f"wall {result['wall_s'] / 60:.1f} min, {result['cpus']} CPUs, load "
                 f"{result['load'][0]:.1f}-{result['load'][-1]:.1f}; observer {result.get('observer_priority', '?')}; "
                 f"{result.get('mock', '')[:160]}")
    lines.append("v med: the fastest joint's median speed at the fault, rad/s; worst stop: the fault to rest "
                 "(|qd| < 1e-3 rad/s on every joint, and staying so) with the largest excess over its bound")
    lines.append("bounds: " + "; ".join(f"{k} {v}" for k, v in BOUNDS.items() if k in result["config"]["kinds"]))
    for r in faults:
        if not r["ok"]:
            lines.append(f"FAILED episode {r['episode']} {r['kind']}: rest {r['stop_s'] * 1e3:.0f}/"
                         f"{r['bound_s'] * 1e3:.0f} ms, intact {r['earlier_intact']}, logged {r['faulted_logged']}, "
                         f"index {r['index_valid']}, "
                         f"recovered {r['recovered']} ({r['reason']}), next {r['next_ok']}; {r['problems']}")
    reasons = sorted({f"{r['kind']}: {r['episode_error'] or '(killed)'} -> {r['reason']}" for r in faults})
    lines.append("what the session said (first per kind):")
    seen: set[str] = set()
    for line in reasons:
        k = line.split(":")[0]
        if k not in seen:
            seen.add(k)
            lines.append("  " + line[:200])
    for r in faults:
        if r["clear_refusal"]:
            lines.append(f"  camera_stall, recovery while still stalled: {r['clear_refusal'][:160]}")
            break
    ok = ok and not clean["errors"] and not ds["problems"] and result.get("finished", True)
    return lines, ok


def _interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["summarise"] and len(argv) == 2:  # the table of a soak's JSON (one still running, too)
        result = json.loads(Path(argv[1]).read_text())
        lines, ok = summarise(result)
        print("\n".join(lines))
        return 0 if ok else 1
    if argv[:1] == ["child"]:
        cp = argparse.ArgumentParser(prog="fault_soak.py child")
        cp.add_argument("--ckpt", type=Path, required=True)
        cp.add_argument("--port-offset", type=int, required=True)
        cp.add_argument("--log", type=Path, required=True)
        cp.add_argument("--max-steps", type=int, default=20)
        cp.add_argument("--width", type=int, default=96)
        cp.add_argument("--height", type=int, default=72)
        cp.add_argument("--task", default="pick-place")
        return child_main(cp.parse_args(argv[1:]))
    ap = argparse.ArgumentParser(description=(__doc__ or "").split("\n")[0])
    ap.add_argument("--ckpt", type=Path, required=True, help="checkpoint to deploy")
    ap.add_argument("--out", type=Path, required=True, help="folder for the log dataset, logs and results")
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--fault-rate", type=float, default=0.33)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--max-steps", type=int, default=20, help="10 Hz steps per episode")
    ap.add_argument("--every-kind", action="store_true", help="the first episodes take every kind once")
    ap.add_argument("--kinds", default=",".join(KINDS), help="comma-separated subset of " + ", ".join(KINDS))
    ap.add_argument("--unlock-delay", type=float, default=5.0, help="the mock's protective-stop unlock delay, s")
    ap.add_argument("--no-mock-realtime", action="store_true", help="leave the mock at normal priority")
    ap.add_argument("--width", type=int, default=96)
    ap.add_argument("--height", type=int, default=72)
    ap.add_argument("--json", type=Path, default=None,
                    help="write every record here, after every episode too (default OUT/fault_soak.json)")
    args = ap.parse_args(argv)
    kinds = tuple(k for k in args.kinds.split(",") if k)
    if not kinds or set(kinds) - set(KINDS):
        ap.error(f"--kinds: choose from {', '.join(KINDS)}")
    if args.episodes < 1 or not 0 <= args.fault_rate <= 1 or args.max_steps < 8:
        ap.error("--episodes >= 1, --fault-rate in [0, 1], --max-steps >= 8")
    cfg = SoakConfig(ckpt=args.ckpt, out=args.out, episodes=args.episodes, fault_rate=args.fault_rate,
                     seed=args.seed, max_steps=args.max_steps, every_kind=args.every_kind, kinds=kinds,
                     unlock_delay=args.unlock_delay, mock_realtime=not args.no_mock_realtime, width=args.width,
                     height=args.height)
    signal.signal(signal.SIGTERM, _interrupt)
    result = run_soak(cfg, progress=args.json or args.out / "fault_soak.json")
    lines, ok = summarise(result)
    print()
    print(f"fault soak: {args.episodes} episodes, fault rate {args.fault_rate:g}, seed {args.seed}, "
          f"{args.max_steps} steps each")
    print("\n".join(lines))
    print("PASS" if ok else "FAIL")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
