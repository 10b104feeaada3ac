"""The deploy engine: first-frame mask, then the one closed loop (`app.rollout.run_episode`) on a `RigEnv`.

One control thread owns the robot, the camera and the renderer; the screen (or the headless
command) sends it commands and reads `Snapshot`s. The stop key must halt the arm within one
control cycle, but the loop only looks at `should_stop` between 10 Hz steps, so the env reaches
the robot through `HaltableRobot`: once halted, the very next servo call stops the arm, and the
loop ends the episode as stopped and logged. Each run is written as an MCAP episode of the log
dataset (teleop "policy"), dry runs included.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from sgdapp.app.eval_logging import PolicyViewLog, log_step, log_target
from sgdapp.app.hardware import Rig
from sgdapp.app.masking import TrackingLabeler, obs_frame
from sgdapp.app.rig_env import HaltedError, RigEnv
from sgdapp.app.rollout import ChunkPolicy, EpisodeSettings, OracleLabeler, RolloutResult, StepRecord, run_episode
from sgdapp.drivers.interfaces import Observation, ProtectiveStopError, ProtectiveStopRecovery
from sgdapp.recorder.dataset import Dataset
from sgdapp.recorder.writer import EpisodeInfo

log = logging.getLogger(__name__)


@dataclass
class DeploySnapshot:
    mode: str = "starting"  # starting | mask | running | done | error | closed
    obs: Observation | None = None
    labels: np.ndarray | None = None
    step: int = 0
    seed: int = 0
    episode: int = 0
    result: RolloutResult | None = None
    message: str = ""
    robot_status: str = ""
    recovery: tuple[str, ...] = ()
    """After a fault the session can recover from (`recover`): the steps, the operator's first."""
    fault_title: str = ""  # what that fault was, in two words ("Protective stop", "Gripper fault", ...)
    policy_ms: float = 0.0
    logged: list[Path] = field(default_factory=list)


@dataclass(frozen=True)
class DeployOptions:
    task: str = "pick-place"
    checkpoint: str = ""
    mask: str = "click"  # click | oracle
    tracker: str = "reproject"
    max_steps: int = 200
    dry_run: bool = False
    seed: int = 0
    log_dir: Path | None = None
    extra_steps: int = 0
    log_policy_view: bool = True  # the log also keeps the policy's chunks and targets...
    log_policy_cloud: bool = True  # ...and its clouds (see app.eval_logging.PolicyViewLog)


class DeploySession:
    """Owns the deploy control thread; `prepare`, `run`, `halt`, `recover` may be called from any thread."""

    def __init__(self, rig: Rig, policy: ChunkPolicy, options: DeployOptions) -> None:
        self.rig, self.policy, self.options = rig, policy, options
        # A real controller's watchdog halts the arm when a step's work outlasts it: the env streams
        # from a servo thread there (see app.rig_env).
        self.env = RigEnv(rig, max_steps=options.max_steps, dry_run=options.dry_run)
        self.halted = self.env.halted
        self.robot = self.env.robot
        self._commands: queue.Queue[tuple[str, Any]] = queue.Queue()
        self._closing = threading.Event()
        self._lock = threading.Lock()
        self._snap = DeploySnapshot(seed=options.seed)
        self._thread: threading.Thread | None = None
        self.seed = options.seed
        self.results: list[RolloutResult] = []
        self.log = Dataset.create(options.log_dir) if options.log_dir is not None else None
        self._segmenter: Any = None  # the click segmenter, made on first use
        self.last_fault: BaseException | None = None
        """What ended the last episode or command early (None after a clean one or a recovery)."""

    # -- lifecycle -------------------------------------------------------------------------------
    def start(self) -> DeploySession:
        self._thread = threading.Thread(target=self._loop, name="sgdapp-deploy", daemon=True)
        self._thread.start()
        return self

    def close(self, timeout: float = 15.0) -> None:
        self.halted.set()
        self._closing.set()
        self._commands.put(("quit", None))
        if self._thread is not None:
            self._thread.join(timeout)
        else:  # run in the caller's thread (headless): free the camera there
            self.env.release_camera()
        self._publish(mode="closed")

    @property
    def snapshot(self) -> DeploySnapshot:
        with self._lock:
            return self._snap

    def _publish(self, **changes: Any) -> None:
        with self._lock:
            self._snap = replace(self._snap, **changes)

    # -- commands --------------------------------------------------------------------------------
    def prepare(self, seed: int | None = None) -> None:
        """New scene (stand-in: reset to `seed`; real arm: go home) and show its first frame for masking."""
        self._commands.put(("prepare", seed))

    def run(self, labels: np.ndarray | None) -> None:
        """Start the closed loop from an accepted first-frame mask (None with the oracle)."""
        self._commands.put(("run", labels))

    def halt(self) -> None:
        self.env.halt()

    def recover(self) -> None:
        """Recover from the fault that ended the last episode (see `recover_from`)."""
        self._commands.put(("recover", None))

    def segment(self, obs: Observation, points: list) -> np.ndarray:
        """First-frame mask from clicks (click segmenter) or the renderer (oracle). UI thread; pure numpy."""
        if self.options.mask == "oracle":
            if obs.labels is None:
                raise ValueError("the oracle mask needs the stand-in's renderer labels (--robot sim)")
            return OracleLabeler().first(obs)
        if self._segmenter is None:
            from sgdapp.app.masking import make_segmenter

            self._segmenter = make_segmenter("click")
        return np.asarray(self._segmenter.segment(obs_frame(obs), points), np.int32)

    # -- the control thread -------------------------------------------------------------------------
    def _loop(self) -> None:
        try:
            while not self._closing.is_set():
                try:
                    cmd, arg = self._commands.get(timeout=0.1)
                except queue.Empty:
                    continue
                if cmd == "quit":
                    break
                try:
                    self._handle(cmd, arg)
                except Exception as exc:  # keep the session alive and say what happened
                    log.exception("deploy command %s failed", cmd)
                    if cmd != "recover":  # a refused recovery leaves the fault it was for to recover from
                        self.last_fault = exc
                    self.rig.robot.stop()
                    self._publish(mode="error", message=f"{type(exc).__name__}: {exc}", **self._fault(exc))
        finally:
            self.env.release_camera()

    @staticmethod
    def _fault(exc: BaseException | None) -> dict[str, Any]:
        """The snapshot's fields for a fault `recover` can deal with (empty for the others)."""
        if isinstance(exc, ProtectiveStopError):
            return {"recovery": tuple(exc.recovery), "robot_status": "PROTECTIVE STOP",
                    "fault_title": "Protective stop"}
        from sgdapp.drivers.camera_watchdog import CameraStallError
        from sgdapp.drivers.robotiq import GripperError
        from sgdapp.drivers.ur5e.robot import ControlProgramError
        from sgdapp.drivers.ur5e.rtde_client import RTDEConnectionError

        steps = {
            GripperError: ("Gripper fault", ("Check the gripper: an obstruction, its cable, the URCap.",
                                             "The app resets the gripper (deactivate, reactivate).")),
            RTDEConnectionError: ("Connection lost", ("Check the network between this computer and the controller.",
                                                      "The app reconnects and restarts its control program.")),
            ControlProgramError: ("Control program stopped", ("Check why it stopped (pendant, dashboard, a halt).",
                                                              "The app restarts its control program.")),
            CameraStallError: ("Camera stalled", ("Check the camera's cable and driver.",
                                                  "The app waits for a fresh frame.")),
        }
        for cls, (title, recovery) in steps.items():
            if isinstance(exc, cls):
                return {"recovery": recovery, "fault_title": title}
        return {}

    def _handle(self, cmd: str, arg: Any) -> None:
        if cmd == "prepare":
            if arg is not None:
                self.seed = int(arg)
            obs = self.env.reset(self.seed)
            self._publish(mode="mask", obs=obs, labels=None, step=0, seed=self.seed, result=None, recovery=(),
                          fault_title="",
                          robot_status=self._robot_status(),
                          message="click the task objects (enter accepts)" if self.options.mask == "click"
                          else "oracle mask: enter starts")
        elif cmd == "run":
            self._run_episode(arg)
        elif cmd == "recover":
            done = self.recover_from(arg if arg is not None else self.last_fault)
            self.last_fault = None
            self._publish(mode="done", recovery=(), fault_title="", robot_status=self._robot_status(),
                          message=f"{done}; n starts a new episode")

    def recover_from(self, fault: BaseException | None) -> str:
        """Bring the rig back after `fault` ended an episode; returns what was done, in words.

        Raises an `SgdappError` whose message says why not where this cannot be done from the app
        (an emergency stop, a camera that stays stalled, a gripper whose fault a reset does not clear).
        Run it only once the cause has been looked at: a protective stop is unlocked, as the pendant
        would after the operator's check.
        """
        from sgdapp.drivers.camera_watchdog import CameraStallError
        from sgdapp.drivers.interfaces import RobotError
        from sgdapp.drivers.robotiq import GripperError
        from sgdapp.drivers.ur5e.robot import ControlProgramError
        from sgdapp.drivers.ur5e.rtde_client import RTDEConnectionError
        from sgdapp.drivers.ur5e.servo_process import ServoProcessError

        robot: Any = self.rig.robot

        def need(method: str, what: str) -> Any:
            fn = getattr(robot, method, None)
            if fn is None:
                raise RobotError(f"cannot recover from {what}: this robot has no {method}")
            return fn

        if fault is None:
            return "nothing to recover"
        if isinstance(fault, ProtectiveStopError):
            if not isinstance(robot, ProtectiveStopRecovery):
                raise RobotError("this robot has no protective-stop recovery (the stand-in never stops)")
            robot.recover_protective_stop()
            return "protective stop cleared, program restarted"
        if isinstance(fault, GripperError):
            need("recover_gripper", "a gripper fault")()
            return "gripper reset"
        if isinstance(fault, ServoProcessError):
            raise RobotError(f"cannot recover here: {fault}; restart sgdapp deploy")
        if isinstance(fault, RTDEConnectionError):
            need("reconnect", "a lost connection")()
            return "reconnected to the controller, program restarted"
        if isinstance(fault, ControlProgramError):
            need("start_program", "a stopped program")()
            return "control program restarted"
        if isinstance(fault, CameraStallError):
            self.env.observe()  # raises CameraStallError again while no frame comes
            return "the camera delivers frames again"
        if isinstance(fault, RobotError) and "emergency stop" in str(fault):
            raise RobotError("cannot recover from an emergency stop here: release it on the pendant, power on "
                             "and release the brakes, then restart sgdapp deploy")
        return "nothing to recover"

    def _robot_status(self) -> str:
        dash = getattr(self.rig.robot, "dashboard", None)
        if dash is None:
            return "stand-in" if self.rig.kind == "sim" else ""
        try:
            return f"robot {dash.robot_mode()}  safety {dash.safety_mode()}"
        except Exception as exc:  # the dashboard is informative only
            return f"dashboard unavailable: {exc}"

    def _run_episode(self, labels: np.ndarray | None) -> None:
        opts = self.options
        self.env.clear_halt()
        if opts.mask == "oracle":
            labeler: Any = OracleLabeler()
        else:
            if labels is None or not np.any(labels > 0):
                self._publish(message="the mask is empty: click at least one object")
                return
            from sgdapp.app.masking import make_tracker

            labeler = TrackingLabeler(labels, make_tracker(opts.tracker))
        if self.log is None:
            result = self._rollout(labeler, None)
        else:
            info = EpisodeInfo(task=opts.task, robot=self.rig.kind, camera=self.rig.camera.info, teleop="policy",
                               seed=self.seed, operator_note=f"deploy of {opts.checkpoint}",
                               extra={"checkpoint": opts.checkpoint, "dry_run": opts.dry_run, "mask": opts.mask})
            with self.log.lock():  # released however the episode ends, so the next one can log
                writer = self.log.begin_episode(info)
                result = None
                try:
                    result = self._rollout(labeler, writer)
                finally:
                    ok = bool(result.success) if result is not None else False
                    note = (result.error or "") if result is not None else "interrupted"
                    entry = self.log.finish_episode(writer, success=ok, note=note)
                    self._publish(logged=[*self.snapshot.logged, entry.path])
        assert result is not None  # the rollout returned: only an exception leaves it unset
        self.results.append(result)
        self.last_fault = result.fault
        fault = self._fault(result.fault)
        verdict = "success" if result.success else ("stopped" if self.halted.is_set() else "failed")
        self._publish(mode="error" if fault else "done", result=result, episode=len(self.results),
                      policy_ms=float(np.median(result.policy_ms)) if result.policy_ms else 0.0,
                      robot_status=fault.get("robot_status") or self._robot_status(),
                      recovery=fault.get("recovery", ()), fault_title=fault.get("fault_title", ""),
                      message=f"episode {len(self.results)}: {verdict} after {result.steps} steps"
                              f"{' (' + result.error + ')' if result.error else ''}; n: next scene, escape: quit")
        self.seed += 1

    def _rollout(self, labeler: Any, writer: Any) -> RolloutResult:
        """The closed loop from a fresh observation, every step logged to `writer` (if any)."""
        opts = self.options
        started = time.monotonic()
        self._publish(mode="running", step=0, message="running: space stops the arm")
        view_log = PolicyViewLog.from_flags(opts.log_policy_view, opts.log_policy_cloud)

        def on_step(rec: StepRecord) -> None:
            if writer is not None:
                log_step(writer, rec, view_log)
            poll = rec.step % 10 == 0 and self.rig.kind != "sim"  # the dashboard is slow: 1 Hz is plenty
            status = self._robot_status() if poll else self.snapshot.robot_status
            self._publish(obs=rec.obs, labels=rec.obs.labels, step=rec.step + 1, robot_status=status,
                          message=f"running {time.monotonic() - started:5.1f} s: space stops the arm")

        def after_step(rec: StepRecord) -> None:
            if writer is not None:
                log_target(writer, rec, view_log)

        try:
            first = self.env.observe()
        except Exception as exc:  # a stalled camera, a lost state stream: the episode ends before its first step
            self.env.end_episode(exc)
            return RolloutResult(success=False, steps=0, steps_to_success=None, error=f"{type(exc).__name__}: {exc}",
                                 fault=exc)
        result = run_episode(self.env, self.policy, labeler, first,
                             EpisodeSettings(max_steps=opts.max_steps, extra_steps=opts.extra_steps),
                             on_step=on_step, should_stop=self.halted.is_set, after_step=after_step)
        if self.halted.is_set() and (result.error is None or isinstance(result.fault, HaltedError)):
            result.error = "stopped by the operator"
        return result
