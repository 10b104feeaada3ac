"""`sgdapp replay`: show an episode (or a whole dataset) in Rerun.

Writes a `.rrd` (`--save`), opens a viewer (`--spawn`) or serves the recording over gRPC on
127.0.0.1 only (`--serve`); the bare `rerun` binary would listen on every interface.
"""

from __future__ import annotations

import argparse
import shutil
import signal
import subprocess
import sys
import tempfile
from pathlib import Path

from sgdapp.app.errors import CliError


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("replay", help="replay an episode or dataset in Rerun",
                       description="Log EPISODE.mcap (or every episode of DATASET) to Rerun.")
    p.add_argument("target", type=Path, help="an episode .mcap file or a dataset folder")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--save", type=Path, metavar="OUT.rrd", help="write a Rerun recording file")
    g.add_argument("--spawn", action="store_true", help="open a Rerun viewer (bound to 127.0.0.1)")
    g.add_argument("--serve", action="store_true", help="serve over gRPC on 127.0.0.1 until interrupted")
    p.add_argument("--port", type=int, default=9876, help="port for --serve / --spawn (default 9876)")
    p.add_argument("--all", action="store_true", help="with a dataset: include failed and incomplete episodes")
    p.add_argument("--point-stride", type=int, default=2, help="subsample the point cloud by this per axis")
    p.add_argument("--skip-damaged", action="store_true",
                   help="show the intact frames of damaged episodes, with a warning (default: refuse them)")
    p.set_defaults(func=run)


def _episodes(target: Path, include_all: bool) -> list[tuple[str, Path]]:
    from sgdapp.recorder.dataset import Dataset, DatasetError

    if target.is_dir():
        try:
            ds = Dataset.open(target)
        except DatasetError as exc:
            raise CliError(str(exc)) from exc
        entries = ds.episodes(include_incomplete=include_all, include_failed=include_all)
        if not entries:
            raise CliError(f"{target}: no episodes to replay" + ("" if include_all else " (try --all)"))
        return [(f"episodes/{e.path.stem}", e.path) for e in entries]
    if not target.is_file():
        raise CliError(f"{target}: no such file or folder")
    return [("", target)]


def run(args: argparse.Namespace) -> int:
    if args.point_stride < 1:
        raise CliError("--point-stride must be at least 1")
    episodes = _episodes(args.target, args.all)
    if args.save is not None:
        return _save(episodes, args.save, args.point_stride, args.skip_damaged)
    # --spawn / --serve: the recording is only the viewer's input, so it lives in a temporary
    # folder that goes when the viewer or server stops (a dataset's recording is tens of MB).
    previous = {sig: signal.signal(sig, _exit_on_signal) for sig in (signal.SIGTERM, signal.SIGHUP)}
    try:
        with tempfile.TemporaryDirectory(prefix="sgdapp-replay-") as tmp:
            return _view(episodes, Path(tmp), args)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def _exit_on_signal(signum: int, _frame: object) -> None:
    """Stopped while writing the recording: unwind, so the temporary folder is removed."""
    raise SystemExit(128 + signum)


def _view(episodes: list[tuple[str, Path]], tmp: Path, args: argparse.Namespace) -> int:
    out = tmp / f"{args.target.stem or 'replay'}.rrd"
    _save(episodes, out, args.point_stride, args.skip_damaged)
    cmd = [_rerun_binary(), "--bind", "127.0.0.1", "--port", str(args.port)]
    if args.serve:
        cmd.append("--serve-grpc")
        print(f"serving on rerun+http://127.0.0.1:{args.port}/proxy (Ctrl-C to stop)", file=sys.stderr)
    cmd.append(str(out))
    return _run_child(cmd)


def _save(episodes: list[tuple[str, Path]], out: Path, point_stride: int, skip_damaged: bool = False) -> int:
    from sgdapp.recorder.reader import EpisodeError
    from sgdapp.recorder.replay import ReplayConfig, save_rrd

    try:
        counts = save_rrd(episodes, out, config=ReplayConfig(point_stride=point_stride, skip_damaged=skip_damaged))
    except EpisodeError as exc:
        raise CliError(str(exc)) from exc
    frames = sum(counts.values())
    print(f"logged {len(counts)} episode(s), {frames} frames -> {out}", file=sys.stderr)
    return 0


def _rerun_binary() -> str:
    """The viewer/server binary shipped with rerun-sdk (run directly, so stopping us stops it)."""
    try:
        import rerun_cli

        exe = Path(rerun_cli.__file__).with_name("rerun")
        if exe.exists():
            return str(exe)
    except ImportError:
        pass
    found = shutil.which("rerun")
    if found is None:
        raise CliError("cannot find the `rerun` binary (it ships with rerun-sdk)")
    return found


def _run_child(cmd: list[str]) -> int:
    """Run the viewer/server in the foreground; SIGTERM, SIGHUP or Ctrl-C stop it too."""
    proc = subprocess.Popen(cmd)

    def stop(signum, _frame):
        proc.terminate()

    previous = {sig: signal.signal(sig, stop) for sig in (signal.SIGTERM, signal.SIGHUP)}
    try:
        return proc.wait()
    except KeyboardInterrupt:
        proc.terminate()
        return 130
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        if proc.poll() is None:
            try:
                proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
