"""The interactive recorder's engine: a control thread, commands from the UI, snapshots back.

It records with the recorder's own loop (`app.recording.record_episode`) so the TUI and the
headless path write identical episodes. The UI thread never touches the robot or MuJoCo: keys
become commands (start, stop, halt, reset, discard, marks) and jog requests on the
`TeleopOperator`; the control thread publishes a `Snapshot` after every step. The dataset lock
is held for the whole session, so a second recorder on the same folder is refused.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from sgdapp.app.hardware import Rig
from sgdapp.app.recording import record_episode
from sgdapp.app.rig_env import RigEnv
from sgdapp.app.teleop import TeleopOperator
from sgdapp.drivers.interfaces import Action, CameraInfo, Observation
from sgdapp.recorder.dataset import Dataset, DatasetError, EpisodeEntry
from sgdapp.recorder.reader import EpisodeError, EpisodeReader
from sgdapp.recorder.writer import EpisodeInfo, WriterConfig

log = logging.getLogger(__name__)


class ResumeMismatchError(DatasetError):
    """The existing dataset was recorded with another robot, camera or task."""


def check_resume(ds: Dataset, task: str, robot: str, camera: Any) -> int:
    """Refuse to append to a dataset of another task/robot/camera; return how many episodes it has.

    The first indexed episode's metadata is the reference: mixing set-ups would silently
    poison training (other intrinsics, another arm, another skill).
    """
    entries = sorted(ds.entries, key=lambda e: e.id)
    if not entries:
        return 0
    ref = next((e for e in entries if e.path.is_file()), None)
    if ref is None:
        return len(entries)
    try:
        with EpisodeReader(ref.path) as ep:
            md = ep.metadata
    except EpisodeError as exc:
        raise ResumeMismatchError(f"{ref.path}: cannot read the dataset's first episode to check it: {exc}") from exc
    problems = []
    if md.get("task") != task:
        problems.append(f"task is {md.get('task')!r}, not {task!r}")
    if md.get("robot") != robot:
        problems.append(f"robot is {md.get('robot')!r}, not {robot!r}")
    size = (int(camera.width), int(camera.height))
    if (md.get("width"), md.get("height")) != size:
        problems.append(f"camera is {md.get('width')}x{md.get('height')}, not {size[0]}x{size[1]}")
    elif md.get("K") is not None and not np.allclose(np.asarray(md["K"], float), np.asarray(camera.K, float),
                                                     rtol=1e-3, atol=1e-3):
        problems.append("camera intrinsics differ")
    if md.get("camera_name") not in (None, camera.name):
        problems.append(f"camera is {md.get('camera_name')!r}, not {camera.name!r}")
    if problems:
        raise ResumeMismatchError(f"{ds.root}: cannot append to this dataset: its {'; '.join(problems)}. "
                                  "Record into a new folder (--out).")
    return len(entries)


@dataclass
class Snapshot:
    """What the screen shows; replaced (never mutated) by the control thread."""

    mode: str = "starting"  # idle | recording | resetting | halted | error | closed
    obs: Observation | None = None
    episode: int = 0  # episodes recorded in this dataset (including earlier sessions)
    target: int = 10
    frame: int = 0
    elapsed: float = 0.0
    dropped: int = 0
    seed: int = 0
    speed: float = 1.0
    gripper: float = 0.0
    message: str = ""
    last: EpisodeEntry | None = None
    entries: list[EpisodeEntry] = field(default_factory=list)


class _EpisodeSource:
    """The rig env with a user 'stop' folded into `done`, so record_episode ends cleanly."""

    def __init__(self, inner: RigEnv, stop: threading.Event) -> None:
        self.inner, self.stop = inner, stop

    @property
    def camera_info(self) -> CameraInfo:
        return self.inner.camera_info

    @property
    def done(self) -> bool:
        done = self.inner.done or self.stop.is_set()
        if done:
            self.inner.pause()  # the writer closes and hashes the file next: hold the arm meanwhile
        return done

    def reset(self, seed: int) -> Observation:
        return self.inner.reset(seed)

    def step(self, action: Action) -> Observation:
        return self.inner.teleop_step(action)

    def recorded_action(self, obs: Observation, action: Action) -> Action:
        return self.inner.recorded_action(obs, action)

    def success(self) -> bool:
        return self.inner.success()


class RecordSession:
    """Owns the control thread. Methods other than `run` may be called from any thread."""

    def __init__(self, rig: Rig, dataset: Path, task: str, episodes: int = 10, seed: int | None = None,
                 operator: Any = None, teleop: str = "keyboard", writer: WriterConfig | None = None,
                 max_steps: int | None = None, idle_hz: float = 10.0, extra_steps: int = 3, note: str = "") -> None:
        self.rig = rig
        self.task = task
        self.target = episodes
        self.teleop_name = teleop
        self.teleop = operator if isinstance(operator, TeleopOperator) else TeleopOperator()
        self.operator = operator or self.teleop
        self.writer_config = writer or WriterConfig()
        self.extra_steps = extra_steps
        self.note = note
        self.idle_period = 1.0 / idle_hz
        self.source = RigEnv(rig, max_steps=max_steps)
        self.ds = Dataset.create(dataset)
        existing = check_resume(self.ds, task, rig.kind, self.source.camera_info)
        seeds = [e.seed for e in self.ds.entries if e.seed is not None]
        self.seed = seed if seed is not None else (max(seeds) + 1 if seeds else 0)
        self._commands: queue.Queue[tuple[str, Any]] = queue.Queue()
        self._stop_episode = threading.Event()
        self._closing = threading.Event()
        self._lock = threading.Lock()
        self._snap = Snapshot(episode=existing, target=episodes, seed=self.seed,
                              entries=sorted(self.ds.entries, key=lambda e: e.id))
        self._thread: threading.Thread | None = None
        self._dataset_lock: Any = None  # the dataset lock's context, held from start to close
        self._holding = False
        self._recording = threading.Event()  # an episode is queued or running
        self.error: BaseException | None = None

    # -- lifecycle ---------------------------------------------------------------------------
    def start(self) -> RecordSession:
        self._dataset_lock = self.ds.lock()
        self._dataset_lock.__enter__()
        self._thread = threading.Thread(target=self.run, name="sgdapp-record", daemon=True)
        self._thread.start()
        return self

    def close(self, timeout: float = 10.0) -> None:
        """Stop any episode (it is kept), stop the thread, release the dataset lock."""
        self._stop_episode.set()
        self._closing.set()
        if self._thread is not None:
            self._thread.join(timeout)
        if self._dataset_lock is not None:
            self._dataset_lock.__exit__(None, None, None)
            self._dataset_lock = None
        self._publish(mode="closed")

    @property
    def snapshot(self) -> Snapshot:
        with self._lock:
            return self._snap

    def _publish(self, **changes: Any) -> None:
        with self._lock:
            d = dict(self._snap.__dict__)
            d.update(changes)
            d["speed"] = self.teleop.speed
            d["gripper"] = self.teleop.gripper
            self._snap = Snapshot(**d)

    # -- commands (UI thread) -----------------------------------------------------------------
    def start_episode(self) -> None:
        self._stop_episode.clear()
        self._commands.put(("start", None))

    def stop_episode(self) -> None:
        self._stop_episode.set()

    def toggle_episode(self) -> None:
        """Enter: stop the running (or about to start) episode, else start one."""
        if self._recording.is_set():
            log.info("enter: stopping the episode")
            self.stop_episode()
        else:
            log.info("enter: starting an episode")
            self._recording.set()  # a second enter before the thread picks the start up stops it
            self.start_episode()

    def halt(self) -> None:
        """Space bar: the arm stops within one control cycle; a running episode ends and is kept."""
        self.teleop.clear()
        self.source.halt()
        self._stop_episode.set()

    def reset_phase(self) -> None:
        self._commands.put(("reset", None))

    def discard_last(self) -> None:
        self._commands.put(("discard", None))

    def mark(self, success: bool) -> None:
        self._commands.put(("mark", success))

    # -- the control thread ----------------------------------------------------------------------
    def run(self) -> None:
        try:
            obs = self.source.observe()
            self._publish(mode="idle", obs=obs, message="ready: enter starts an episode")
            while not self._closing.is_set():
                try:
                    cmd, arg = self._commands.get_nowait()
                except queue.Empty:
                    self._idle_step()
                    continue
                self._handle(cmd, arg)
        except BaseException as exc:  # keep the UI alive and say what happened
            self.error = exc
            log.exception("record session failed")
            self._publish(mode="error", message=f"error: {type(exc).__name__}: {exc}")
        finally:
            self.source.release_camera()

    def _handle(self, cmd: str, arg: Any) -> None:
        if not self.source.halted.is_set():
            self.source.pause()
        if cmd == "start":
            self._record_one()
        elif cmd == "reset":
            self._publish(mode="resetting", message="reset: returning home")
            self.seed += 1
            obs = self.source.reset(self.seed)
            self.teleop.clear()
            self.teleop.set_gripper(0.0)
            self._publish(mode="idle", obs=obs, seed=self.seed, message=f"home; next seed {self.seed}")
        elif cmd == "discard":
            if not self.ds.entries:
                self._publish(message="nothing to discard")
                return
            gone = self.ds.discard_last()
            self.seed = gone.seed if gone.seed is not None else self.seed
            self._publish(episode=len(self.ds.entries), last=None, seed=self.seed,
                          entries=sorted(self.ds.entries, key=lambda e: e.id),
                          message=f"discarded episode {gone.id} (moved to trash/); enter records it again")
        elif cmd == "mark":
            last = self.snapshot.last
            if last is None:
                self._publish(message="no episode to mark yet")
                return
            entry = self.ds.update_entry(last.id, success=bool(arg))
            self._publish(last=entry, entries=sorted(self.ds.entries, key=lambda e: e.id),
                          message=f"episode {entry.id} marked {'success' if arg else 'failure'}")

    def _idle_step(self) -> None:
        t0 = time.monotonic()
        if self.source.halted.is_set():
            obs = self.source.observe()
            mode = self.snapshot.mode
            self._publish(obs=obs, mode="error" if mode == "error" else "halted")
        elif self.source.motion_done and not np.any(self.teleop.pending) and not self.teleop.sources:
            if not self._holding:  # nothing to do: hold still and just watch
                self.source.pause()
                self._holding = True
            self.source.set_gripper(self.teleop.gripper)
            self._publish(obs=self.source.observe(), mode="idle")
        else:
            self._holding = False
            obs = self.source.idle(self.teleop.act(None))  # jogging works between episodes too
            self._publish(obs=obs, mode="idle")
        rest = self.idle_period - (time.monotonic() - t0)
        if rest > 0:
            self._closing.wait(rest)

    def _record_one(self) -> None:
        self._recording.set()
        try:
            self._record_episode()
        finally:
            self._recording.clear()

    def _record_episode(self) -> None:
        self._holding = False
        self.source.clear_halt()
        self.teleop.clear()
        self.teleop.set_gripper(0.0)
        seed = self.seed
        info = EpisodeInfo(task=self.task, robot=self.rig.kind, camera=self.source.camera_info,
                           teleop=self.teleop_name, seed=seed, operator_note=self.note,
                           extra={"control_hz": self.source.control_hz, "interactive": True})
        src = _EpisodeSource(self.source, self._stop_episode)
        started = time.monotonic()
        n_before = len(self.ds.entries)
        self._publish(mode="recording", frame=0, elapsed=0.0, dropped=0, message=f"recording (seed {seed})")

        def on_frame(ep_id: int, frame: int, obs: Observation) -> None:
            self._publish(obs=obs, frame=frame + 1, elapsed=time.monotonic() - started)

        try:
            entry = record_episode(self.ds, src, self.operator, info, seed, self.writer_config, self.extra_steps,
                                   on_frame, qd=lambda: self.rig.robot.state().qd)
        except Exception as exc:  # robot gone, camera silent: the partial episode is kept
            self.source.halt()
            entry = None
            if len(self.ds.entries) > n_before:
                newest = max(self.ds.entries, key=lambda e: e.id)
                entry = self.ds.update_entry(newest.id, complete=False, success=False)
            kept = (f"episode {entry.id} kept, marked incomplete" if entry is not None
                    else "the partial file stays in episodes/: run `sgdapp dataset repair`")
            self._publish(mode="error", last=entry, episode=len(self.ds.entries),
                          entries=sorted(self.ds.entries, key=lambda e: e.id),
                          message=f"{type(exc).__name__}: {exc} -- {kept}")
            self.error = exc
            return
        halted = self.source.halted.is_set()
        if entry is None:
            return
        if halted:
            entry = self.ds.update_entry(entry.id, note=(entry.note + " halted by the operator").strip())
        self.seed += 1
        verdict = {True: "success", False: "failed", None: "unmarked"}[entry.success]
        self._publish(mode="halted" if halted else "idle", last=entry, episode=len(self.ds.entries),
                      seed=self.seed, dropped=entry.dropped, entries=sorted(self.ds.entries, key=lambda e: e.id),
                      message=(f"episode {entry.id}: {entry.frames} frames, {verdict}"
                               f"{' (halted)' if halted else ''}; y/n marks it, d discards it"))
