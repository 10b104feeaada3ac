"""Deploy soak of the UR5e's 500 Hz stream: does it keep time while the policy thinks?

    python benchmarks/servo_soak.py --ckpt CKPT --minutes 10 [--rates 500,125] [--app tui|headless]
        [--servo process|thread] [--burners 2] [--priority auto|none] [--out soak.json]

Per rate, `sgdapp mock-ur` runs in its own process (CB3 version at 125 Hz; with --mock-realtime
it asks for SCHED_FIFO, as a controller's cycle is hard real time), `--burners` processes spin on
the CPU, each in a session of its own (other users' jobs), and this process deploys the
checkpoint against the mock for `--minutes`: camera frames rendered by the stand-in, the click
mask tracked, inference, every episode recorded, and with `--app tui` the deploy screen driven
headless by Textual's pilot (it renders as it would on a terminal). Episodes run back to back
(go home, mask, run) until the time is up.

Reported per rate, from the stream's own measurements (drivers/loop_stats.py; the servo
process's, or the in-process thread's with --servo thread) and the mock's (`mock-ur --stats`):
- period p50 / p99 / max between two servo writes while streaming, and the p99 of its error
  from the nominal period;
- missed cycles, as the controller counts them: cycles its program began servoing without a fresh
  target from the client although the client had had at least half a period since the last state
  package (stale%: all cycles without a fresh target, the mock's own late cycles included; the
  cycles the mock lost altogether are counted apart);
- target -> servo: the app's new target sent -> the stream's first servo write towards it, and
  that write -> the controller's state package echoing it (an upper bound on write -> servo);
- watchdog trips (halts of the control program; the stream's ControlProgramErrors).
The load average is printed with the table.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
from soak_support import free_offset, object_pixel

os.environ.setdefault("MUJOCO_GL", "egl")


@dataclass(frozen=True)
class SoakConfig:
    ckpt: Path
    minutes: float = 10.0
    rate: int = 500
    app: str = "headless"  # headless | tui
    servo: str = "process"  # process | thread
    burners: int = 2
    priority: str = "auto"  # the servo process's: auto (SCHED_FIFO, else nice), none
    fifo: int = 20  # its SCHED_FIFO priority (the mock's is 10)
    spin: float = 0.0
    mock_realtime: bool = True
    max_steps: int = 100
    width: int = 160
    height: int = 120
    task: str = "pick-place"


# -- the processes around the app -------------------------------------------------------------------
def start_mock(cfg: SoakConfig, offset: int, stats: Path, seconds: float) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "sgdapp.app.cli", "mock-ur", "--powered", "--task", cfg.task,
           "--port-offset", str(offset), "--stats", str(stats), "--seconds", str(seconds)]
    if cfg.rate == 125:
        cmd.append("--cb3")
    if cfg.mock_realtime:
        cmd.append("--realtime")
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    assert proc.stdout is not None
    line = proc.stdout.readline()
    if "mock UR controller" not in line:
        raise RuntimeError(f"mock-ur did not start: {line}")
    print(f"  {line.strip()}", flush=True)
    return proc


def _probe(period: float, priority: str, fifo: int, stop: Any, conn: Any) -> None:
    """The floor: a bare sleep loop at the servo process's priority, during the soak. Its lateness
    is what any loop on this machine would have suffered, whatever it computes."""
    from sgdapp.drivers.loop_stats import Histogram
    from sgdapp.drivers.realtime import PriorityRequest, raise_priority

    got = raise_priority(PriorityRequest(policy="auto" if priority == "auto" else "none", fifo=fifo))
    late = Histogram()
    nxt = time.monotonic()
    parent = os.getppid()
    while not stop.is_set() and os.getppid() == parent:
        nxt += period
        delay = nxt - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        now = time.monotonic()
        late.add(max(0.0, now - nxt))
        if now - nxt > period:
            nxt = now  # skip, as a controller-clocked loop would
    conn.send({"priority": got, "late": late.to_dict()})


def start_probe(cfg: SoakConfig) -> tuple[Any, Any, Any]:
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    stop = ctx.Event()
    parent, child = ctx.Pipe()
    proc = ctx.Process(target=_probe, args=(1.0 / cfg.rate, cfg.priority, cfg.fifo, stop, child), daemon=True)
    proc.start()
    return proc, stop, parent


def stop_probe(probe: tuple[Any, Any, Any]) -> dict[str, Any]:
    proc, stop, conn = probe
    stop.set()
    out = conn.recv() if conn.poll(5.0) else {}
    proc.join(5.0)
    return out


def start_burners(n: int) -> list[subprocess.Popen]:
    return [subprocess.Popen([sys.executable, "-c", "while True: pass"], start_new_session=True)
            for _ in range(n)]


# -- the app ----------------------------------------------------------------------------------------
def _headless(session: Any, t_end: float) -> None:
    from sgdapp.policy.perception.segment import ClickPoint

    while time.monotonic() < t_end:
        session._handle("prepare", None)
        snap = session.snapshot
        if snap.mode == "error":
            raise RuntimeError(snap.message)
        x, y = object_pixel(snap.obs)
        labels = session.segment(snap.obs, [ClickPoint(float(x), float(y), positive=True, obj=1)])
        session._handle("run", labels)
        _report_episode(session)


def _report_episode(session: Any) -> None:
    r = session.snapshot.result
    if r is not None:
        print(f"  episode {len(session.results)}: {r.steps} steps{' (' + r.error + ')' if r.error else ''}",
              flush=True)


async def _tui(session: Any, t_end: float) -> None:
    import textual.app
    import textual.pilot
    from sgdapp.app.tui.app import SgdApp
    from sgdapp.app.tui.deploy_screen import DeployScreen
    from sgdapp.app.tui.mask_screen import ClickableImage

    async def short_idle(min_sleep: float = 0.0, max_sleep: float = 1.0) -> None:
        await asyncio.sleep(0.005)  # the pilot would wait for an idle process, which a control loop never is

    textual.app.wait_for_idle = short_idle  # type: ignore[assignment]
    textual.pilot.wait_for_idle = short_idle  # type: ignore[assignment]

    async def until(pilot: Any, cond: Any, timeout: float = 120.0) -> None:
        end = time.monotonic() + timeout
        while not cond():
            if time.monotonic() > end:
                raise RuntimeError(f"deploy screen stuck: {session.snapshot.mode} {session.snapshot.message}")
            await pilot.pause(0.05)

    app = SgdApp(lambda: DeployScreen(session))
    async with app.run_test(size=(120, 40)) as pilot:
        screen = app.screen
        while time.monotonic() < t_end:
            # The screen has taken up this scene (a click before it does is wiped with the old scene's).
            await until(pilot, lambda: session.snapshot.mode == "error" or (
                session.snapshot.mode == "mask" and screen._mask_for is session.snapshot.obs))
            if session.snapshot.mode == "error":
                raise RuntimeError(session.snapshot.message)
            x, y = object_pixel(session.snapshot.obs)
            view = screen.query_one("#colour", ClickableImage)
            await pilot.click("#colour", offset=view.fit.to_cell(x, y))
            await until(pilot, lambda: screen.labels is not None and bool((screen.labels > 0).any()))
            await pilot.press("enter")
            await until(pilot, lambda: session.snapshot.mode in ("running", "done", "error"))
            await until(pilot, lambda: session.snapshot.mode in ("done", "error"), timeout=600.0)
            _report_episode(session)
            if session.snapshot.mode == "error":
                raise RuntimeError(session.snapshot.message)
            await pilot.press("n")
            await until(pilot, lambda: session.snapshot.mode not in ("done",))
        await pilot.press("escape")


def deploy_for(cfg: SoakConfig, ports: Any, log_dir: Path) -> dict[str, Any]:
    """Deploy episodes back to back for `cfg.minutes`; the stream's stats and what ran."""
    from sgdapp.app.deploy_session import DeployOptions, DeploySession
    from sgdapp.app.hardware import RigSpec, build_rig
    from sgdapp.app.rollout import load_policy
    from sgdapp.drivers.loop_stats import LoopStats
    from sgdapp.drivers.realtime import PriorityRequest
    from sgdapp.drivers.ur5e.servo_process import ProcessRobot, ServoProcessConfig

    policy = load_policy(str(cfg.ckpt))
    servo_cfg = ServoProcessConfig(priority=PriorityRequest(policy="auto" if cfg.priority == "auto" else "none",
                                                            fifo=cfg.fifo), spin=cfg.spin)
    rig = build_rig(RigSpec(robot="ur5e", camera="sim", task=cfg.task, width=cfg.width, height=cfg.height,
                            ports=ports, servo_process=cfg.servo == "process", servo_config=servo_cfg))
    thread_stats = LoopStats(rig.robot.period)
    try:
        session = DeploySession(rig, policy, DeployOptions(task=cfg.task, checkpoint=str(cfg.ckpt), mask="click",
                                                           max_steps=cfg.max_steps, log_dir=log_dir, seed=1000))
        session.env.loop_stats = thread_stats
        priority = getattr(rig.robot, "priority", "in-process thread")
        t0 = time.monotonic()
        t_end = t0 + 60.0 * cfg.minutes
        error = None
        try:
            if cfg.app == "tui":
                asyncio.run(_tui(session, t_end))
            else:
                _headless(session, t_end)
        except Exception as exc:  # keep what was measured until then, and say why it ended early
            error = f"{type(exc).__name__}: {exc}"
            print(f"  the soak ended early: {error}", flush=True)
        wall = time.monotonic() - t0
        results = list(session.results)
        session.close()
        stats = rig.robot.stats() if isinstance(rig.robot, ProcessRobot) else thread_stats
    finally:
        rig.close()
    errors: dict[str, int] = {}
    for r in results:
        if r.error:
            key = r.error.split(":")[0]
            errors[key] = errors.get(key, 0) + 1
    return {"stats": stats.to_dict(), "priority": priority, "episodes": len(results), "error": error,
            "steps": int(sum(r.steps for r in results)), "episode_errors": errors, "wall_s": wall,
            "policy_ms_p50": float(np.median([m for r in results for m in r.policy_ms])) if results else float("nan")}


def run_soak(cfg: SoakConfig) -> dict[str, Any]:
    from sgdapp.drivers.loop_stats import LoopStats
    from sgdapp.drivers.mock_ur.controller import MockPorts

    with tempfile.TemporaryDirectory(prefix="servo-soak-") as tmp:
        offset = free_offset()
        stats_path = Path(tmp) / "mock.json"
        mock = start_mock(cfg, offset, stats_path, 60.0 * cfg.minutes + 600.0)
        burners = start_burners(cfg.burners)
        probe = start_probe(cfg)
        load = [os.getloadavg()[0]]
        try:
            app = deploy_for(cfg, MockPorts().offset(offset), Path(tmp) / "log")
            load.append(os.getloadavg()[0])
        finally:
            floor = stop_probe(probe)
            for b in burners:
                b.kill()
            mock.terminate()
            try:
                mock.wait(20)
            except subprocess.TimeoutExpired:
                mock.kill()
        mock_stats = json.loads(stats_path.read_text()) if stats_path.exists() else {}
    from sgdapp.drivers.loop_stats import Histogram

    st = LoopStats.from_dict(app["stats"])
    servo = max(1, int(mock_stats.get("servo_cycles", 0)))
    missed = int(mock_stats.get("missed_servo_cycles", 0))
    stale = int(mock_stats.get("stale_servo_cycles", 0))
    halts = mock_stats.get("halts", {})
    floor_late = Histogram.from_dict(floor["late"]) if floor else Histogram()
    return {
        "config": {**asdict(cfg), "ckpt": str(cfg.ckpt)}, "app": {k: v for k, v in app.items() if k != "stats"},
        "stream": app["stats"], "mock": mock_stats, "floor": floor, "load": load, "cpus": os.cpu_count(),
        "summary": {
            "rate": cfg.rate, "servo": cfg.servo, "priority": app["priority"], "minutes": app["wall_s"] / 60.0,
            "cycles": st.cycles, "period_p50": st.period.percentile(50) * 1e3,
            "period_p99": st.period.percentile(99) * 1e3, "period_max": st.period.max * 1e3,
            "period_err_p99": st.period_error.percentile(99) * 1e3,
            "react_p99": st.react.percentile(99) * 1e3,
            "arrival_err_p99": st.arrival_error.percentile(99) * 1e3,
            "react_jitter_p99": st.react_jitter.percentile(99) * 1e3,
            "gaps_client": st.missed, "missed": missed, "missed_pct": 100.0 * missed / servo,
            "stale": stale, "stale_pct": 100.0 * stale / servo,
            "servo_cycles": servo, "mock_overruns": int(mock_stats.get("overruns", 0)),
            "mock_late_p99": float(mock_stats.get("cycle_lateness_ms", {}).get("p99", float("nan"))),
            "floor_p99": floor_late.percentile(99) * 1e3, "floor_max": floor_late.max * 1e3,
            "tgt_p50": st.target_latency.percentile(50) * 1e3, "tgt_p99": st.target_latency.percentile(99) * 1e3,
            "echo_p50": st.echo_latency.percentile(50) * 1e3, "echo_p99": st.echo_latency.percentile(99) * 1e3,
            "wd_trips": int(halts.get("HALT_WATCHDOG", 0)), "stream_wd": st.watchdog_trips,
            "episodes": app["episodes"], "load_start": load[0], "load_end": load[-1],
        },
    }


def print_table(rows: list[dict[str, Any]]) -> None:
    head = (f"{'rate':>6} {'servo':>7} {'min':>4} {'cycles':>7} {'p50':>6} {'p99':>6} {'max':>6} {'err99':>6} "
            f"{'arr99':>6} {'rj99':>6} {'react99':>7} {'missed':>6} {'miss%':>6} {'stale%':>6} {'tgt50':>6} "
            f"{'tgt99':>6} {'echo99':>6} {'wd':>3} {'mock99':>6} {'lost':>5} {'floor99':>7} {'eps':>4} {'load':>9}")
    print(head)
    print("-" * len(head))
    for r in rows:
        s = r["summary"]
        print(f"{s['rate']:>4}Hz {s['servo']:>7} {s['minutes']:>4.1f} {s['cycles']:>7} {s['period_p50']:>6.2f} "
              f"{s['period_p99']:>6.2f} {s['period_max']:>6.1f} {s['period_err_p99']:>6.2f} "
              f"{s.get('arrival_err_p99', float('nan')):>6.2f} {s.get('react_jitter_p99', float('nan')):>6.2f} "
              f"{s['react_p99']:>7.2f} "
              f"{s['missed']:>6} {s['missed_pct']:>6.3f} {s['stale_pct']:>6.2f} {s['tgt_p50']:>6.2f} "
              f"{s['tgt_p99']:>6.2f} {s['echo_p99']:>6.2f} {s['wd_trips']:>3} {s['mock_late_p99']:>6.2f} "
              f"{s['mock_overruns']:>5} {s['floor_p99']:>7.2f} {s['episodes']:>4} "
              f"{s['load_start']:>4.1f}-{s['load_end']:<4.1f}")
    print("ms throughout. p50/p99/max: period between servo writes while streaming; err99: p99 of |period - nominal|,")
    print("which splits into arr99 (two state packages' arrival as the stream saw them vs nominal: the controller's")
    print("timing and the stream's wake-up) and rj99 (cycle-to-cycle change of react: the stream's own work); react99:")
    print("state package received -> next target written, p99; missed: cycles the controller's program began")
    print("servoing with no fresh target although the client had had half a period (miss%: of servoing cycles);")
    print("stale%: all such cycles, the mock's own late cycles included; tgt: app target -> first servo write;")
    print("echo99: servo write -> the state package echoing it; wd: watchdog halts; mock99: the mock's cycle start")
    print("lateness p99; lost: cycles the mock overran; floor99: a bare sleep loop's lateness p99 at the servo's")
    print("priority during the soak; eps: episodes; load: 1-min load average at the start and end")
    for r in rows:
        s = r["summary"]
        print(f"{s['rate']} Hz: servo {r['app'].get('priority')}; mock {r['mock'].get('priority', '?')}; floor max "
              f"{s['floor_max']:.1f} ms; {r['app']['steps']} steps, act p50 {r['app']['policy_ms_p50']:.1f} ms; "
              f"episode errors {r['app']['episode_errors'] or 'none'}; gaps seen by the client {s['gaps_client']}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--ckpt", type=Path, required=True, help="checkpoint to deploy (e.g. out/demo/checkpoint)")
    ap.add_argument("--minutes", type=float, default=10.0, help="per rate")
    ap.add_argument("--rates", default="500,125", help="comma-separated: 500 (e-Series), 125 (CB3)")
    ap.add_argument("--app", choices=("tui", "headless"), default="tui")
    ap.add_argument("--servo", choices=("process", "thread"), default="process")
    ap.add_argument("--burners", type=int, default=2)
    ap.add_argument("--priority", choices=("auto", "none"), default="auto")
    ap.add_argument("--fifo", type=int, default=20, help="the servo process's SCHED_FIFO priority (mock: 10)")
    ap.add_argument("--spin", type=float, default=0.0, help="s of busy-waiting before each state package")
    ap.add_argument("--no-mock-realtime", action="store_true", help="leave the mock at normal priority")
    ap.add_argument("--max-steps", type=int, default=100)
    ap.add_argument("--out", type=Path, default=None, help="write every figure as JSON here")
    args = ap.parse_args(argv)
    base = SoakConfig(ckpt=args.ckpt, minutes=args.minutes, app=args.app, servo=args.servo, burners=args.burners,
                      priority=args.priority, fifo=args.fifo, spin=args.spin, mock_realtime=not args.no_mock_realtime,
                      max_steps=args.max_steps)
    rows = []
    for rate in (int(r) for r in args.rates.split(",")):
        print(f"soak at {rate} Hz: {args.minutes:g} min, app {args.app}, servo {args.servo}, {args.burners} burners",
              flush=True)
        rows.append(run_soak(replace(base, rate=rate)))
    print()
    print(f"servo soak: {os.cpu_count()} CPUs, app {args.app}, servo {args.servo}, {args.burners} CPU burners")
    print_table(rows)
    if args.out is not None:
        args.out.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
