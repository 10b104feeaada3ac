"""`sgdapp metaworld record|eval`: the MetaWorld benchmark (needs the .venv-mw environment).

`record` writes scripted expert demos to a dataset that `sgdapp train` reads unchanged;
`eval` rolls a checkpoint (or, with --expert, the scripted policy) out on evaluation seeds.
MetaWorld is imported only when a subcommand runs, so the main environment (without it) still
lists the command.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict
from pathlib import Path

from sgdapp.app.arg_types import add_inference_overrides, camera_offset, checkpoint_folder, region_scale
from sgdapp.app.errors import CliError
from sgdapp.app.provenance import ANY_TASK_HELP, check_task, recorded_view, trained_view

VIEWS = ("corner2", "near")  # sim.metaworld.env.VIEWS (MetaWorld is imported only when a subcommand runs)
DEFAULT_VIEW = "near"  # chosen on the diagnostic seed (docs/results.md, "The near view on every task")
LEGACY_VIEW = "corner2"  # the view of demos recorded before the view was kept with them
VIEW_HELP = ("camera set-up: corner2 (MetaWorld's own pose, 128x128, as DP3 renders it) or near (corner2 moved "
             "near the table as the paper's code does, 256x256)")
EVAL_VIEW_HELP = (VIEW_HELP + "; default: the view the checkpoint's demos were recorded in (the expert: "
                  + DEFAULT_VIEW + "). Another view is a camera-change experiment, and is said so")
INSTALL_HINT = "MetaWorld is not installed here: run `bash scripts/setup_metaworld.sh` and use .venv-mw/bin/sgdapp"


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("metaworld", help="MetaWorld benchmark: record scripted demos, evaluate a checkpoint",
                       description="The paper's MetaWorld tasks through sgdapp's recorder and policy.")
    mw = p.add_subparsers(dest="mw_command", required=True)
    r = mw.add_parser("record", help="record successful scripted-expert demos to a dataset")
    r.add_argument("--task", required=True)
    r.add_argument("--out", required=True, type=Path, help="dataset folder")
    r.add_argument("--demos", type=int, default=10, help="successful demos to keep (default %(default)s)")
    r.add_argument("--first-seed", type=int, default=0, help="first demo seed (demo seeds count up from here)")
    r.add_argument("--view", choices=VIEWS, default=DEFAULT_VIEW, help=VIEW_HELP + " (default %(default)s)")
    r.add_argument("--hold", type=int, default=0, metavar="STEPS",
                   help="steps to go on recording after the first success, the expert still acting "
                        "(default %(default)s)")
    r.set_defaults(func=cmd_record)
    e = mw.add_parser("eval", help="closed-loop rollouts of a checkpoint on evaluation seeds")
    who = e.add_mutually_exclusive_group(required=True)
    who.add_argument("--ckpt", type=Path, help="checkpoint folder (from `sgdapp train`)")
    who.add_argument("--expert", action="store_true",
                     help="MetaWorld's scripted policy instead: the demonstrator's own success on these scenes")
    e.add_argument("--task", required=True)
    e.add_argument("--any-task", action="store_true", help=ANY_TASK_HELP)
    e.add_argument("--episodes", type=int, default=20)
    e.add_argument("--seed", type=int, default=0, help="evaluation seed (selects a disjoint set of scenes)")
    e.add_argument("--region-scale", type=region_scale, default=1.0, help="object start region area scale k")
    e.add_argument("--camera-offset", type=camera_offset, default=(0.0,) * 6, metavar="tx,ty,tz,rx,ry,rz")
    e.add_argument("--steps", type=int, default=None, help="episode length (default: 200, as DP3)")
    e.add_argument("--demos", type=Path, default=None, help="the training dataset: check its seeds are disjoint")
    e.add_argument("--out", type=Path, default=None, help="write the JSON report here")
    e.add_argument("--view", choices=VIEWS, default=None, help=EVAL_VIEW_HELP)
    add_inference_overrides(e)
    e.set_defaults(func=cmd_eval)


def _imports():
    try:
        import metaworld  # noqa: F401
    except ImportError:
        raise CliError(INSTALL_HINT) from None
    from sgdapp.app import metaworld_run
    from sgdapp.sim.metaworld import env as mw

    return metaworld_run, mw


def _check_task(task: str, mw) -> None:
    if task not in mw.TASKS:
        raise CliError(f"unknown MetaWorld task {task!r}; choose from {', '.join(mw.TASKS)}")


def cmd_record(args: argparse.Namespace) -> int:
    run, mw = _imports()
    _check_task(args.task, mw)
    if args.demos < 1:
        raise CliError("--demos must be at least 1")
    try:
        rep = run.record_demos(args.task, args.out, n=args.demos, first_seed=args.first_seed,
                               config=mw.view_config(args.view, args.task), hold=args.hold)
    except run.DemoError as exc:
        raise CliError(str(exc)) from None
    print(json.dumps(asdict(rep), indent=2))
    return 0


def _demos_seeds_and_view(path: Path) -> tuple[list[int], str]:
    """The training dataset's demo seeds (to check the evaluation's are disjoint) and its view."""
    from sgdapp.recorder.dataset import Dataset

    demos = list(Dataset.open(path).episodes())
    return [e.seed for e in demos if e.seed is not None], recorded_view(demos) or LEGACY_VIEW


def _eval_view(args: argparse.Namespace, demos_view: str | None) -> str:
    """`--view`, else the view the checkpoint's demos were recorded in, else that of `--demos`;
    the expert, with neither, gets the default view."""
    if args.ckpt is None:
        return args.view or demos_view or DEFAULT_VIEW
    trained = trained_view(args.ckpt)
    if args.view is not None:
        if trained is not None and trained != args.view:
            print(f"note: {args.ckpt} was trained on demos recorded in view {trained}; evaluating in view "
                  f"{args.view}", file=sys.stderr)
        return args.view
    if trained is not None:
        return trained
    if demos_view is not None:
        return demos_view
    print(f"note: {args.ckpt} does not say which view its demos were recorded in (trained before the view was "
          f"kept, its dataset gone); evaluating in view {LEGACY_VIEW}, the only one before then; pass --view",
          file=sys.stderr)
    return LEGACY_VIEW


def cmd_eval(args: argparse.Namespace) -> int:
    run, mw = _imports()
    from sgdapp.policy.config import ConfigError
    from sgdapp.policy.errors import PolicyError

    _check_task(args.task, mw)
    if args.expert and args.overrides:
        raise CliError("--set changes how a checkpoint is used; the scripted expert has none")
    if args.episodes < 1:
        raise CliError("--episodes must be at least 1")
    if args.ckpt is not None:
        checkpoint_folder(args.ckpt)
        check_task(args.ckpt, f"metaworld/{args.task}", args.any_task)  # the recorder's name for its demos
    demo_seeds, demos_view = _demos_seeds_and_view(args.demos) if args.demos is not None else (None, None)
    view = _eval_view(args, demos_view)
    if demos_view is not None and demos_view != view:
        raise CliError(f"the demos in {args.demos} were recorded with view {demos_view}, not {view}: "
                       f"pass --view {demos_view}")
    cfg = mw.view_config(view, args.task, region_scale=args.region_scale,
                         camera_offset=tuple(args.camera_offset), max_steps=args.steps or mw.EPISODE_STEPS)
    try:
        rep = run.evaluate(None if args.expert else args.ckpt, args.task, args.episodes, args.seed, cfg,
                           demo_seeds=demo_seeds, overrides=args.overrides)
    except (PolicyError, ConfigError) as exc:
        raise CliError(f"cannot evaluate {args.ckpt}: {exc}") from None
    report = rep.to_dict()
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(report, indent=2))
    print(f"{args.task}: {rep.successes}/{rep.episodes} successful ({100 * rep.success_rate:.0f}%, 95% CI "
          f"{100 * rep.ci95_low:.0f}-{100 * rep.ci95_high:.0f}%), k={rep.region_scale:g}, view {view}, "
          f"{rep.wall_s:.0f} s")
    if rep.failures:
        print("failures: " + ", ".join(f"{name} {n}" for name, n in rep.failures.items()))
    from sgdapp.app.evaluation import errors_exit

    return errors_exit(rep)
