"""`sgdapp train` end to end: stand-in demos recorded through the recorder, a short run, resume."""

import json

import numpy as np
import pytest
from sgdapp.app.cli import main

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("data") / "push"
    rc = main(
        [
            "record",
            "--robot",
            "sim",
            "--teleop",
            "expert",
            "--task",
            "push",
            "--episodes",
            "2",
            "--out",
            str(out),
            "--seed",
            "0",
            "--until-success",
            "--headless",
            "--width",
            "160",
            "--height",
            "120",
        ]
    )
    assert rc == 0
    return out


def test_train_writes_a_loadable_checkpoint_and_resumes(dataset, tmp_path, capsys):
    ckpt = tmp_path / "ckpt"
    args = [
        "train",
        str(dataset),
        "--out",
        str(ckpt),
        "--steps",
        "4",
        "--batch",
        "8",
        "--points",
        "64",
        "--device",
        "cpu",
        "--threads",
        "1",
    ]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "2 episodes" in out and "4/4" in out and "steps/s" in out
    assert (dataset / ".sgp-cache").is_dir()
    cfg = json.loads((ckpt / "config.json").read_text())
    assert cfg["sgp"]["n_objects"] == 2 and cfg["sgp"]["n_points"] == 64  # puck and target masks
    from sgdapp.policy.inference import Policy
    from sgdapp.recorder.dataset import Dataset
    from sgdapp.recorder.reader import EpisodeReader

    policy = Policy.from_checkpoint(ckpt, device="cpu")
    with EpisodeReader(Dataset.open(dataset).episodes()[0].path) as ep:
        a = ep.load_arrays()
    obs = {"depth": a.depth[0], "labels": a.labels[0], "K": a.K, "T_base_camera": a.T_base_camera[0], "h": a.h[0]}
    chunk = policy.act([obs])
    assert chunk.shape == (policy.cfg.n_action_steps, 4) and np.all(np.isfinite(chunk))
    # the second run reuses the cache and continues from step 4
    assert main([*args[:5], "6", *args[6:], "--resume"]) == 0
    out = capsys.readouterr().out
    assert "cached" in out and "resuming at step 4" in out and "6/6" in out
    assert json.loads((ckpt / "trainer.json").read_text())["step"] == 6


def test_bad_arguments_and_datasets_are_user_errors(tmp_path, dataset, capsys):
    assert main(["train", str(tmp_path / "missing"), "--out", str(tmp_path / "c")]) == 2
    assert "cannot open dataset" in capsys.readouterr().err
    assert main(["train", str(dataset), "--out", str(tmp_path / "c"), "--batch", "0"]) == 2
    assert "--batch must be positive" in capsys.readouterr().err
    assert (
        main(
            [
                "train",
                str(dataset),
                "--out",
                str(tmp_path / "c"),
                "--resume",
                "--steps",
                "2",
                "--points",
                "64",
                "--threads",
                "1",
            ]
        )
        == 2
    )
    assert "no checkpoint" in capsys.readouterr().err


def test_no_usable_episodes(tmp_path, capsys):
    from sgdapp.recorder.dataset import Dataset

    Dataset.create(tmp_path / "empty")
    assert main(["train", str(tmp_path / "empty"), "--out", str(tmp_path / "c")]) == 2
    assert "no usable episodes" in capsys.readouterr().err


def test_clean_actions_drops_trailing_and_fills_gaps():
    from sgdapp.app.errors import CliError
    from sgdapp.app.training import clean_actions

    a = np.zeros((20, 4))
    a[:, 3] = 1.0
    a[-2:] = np.nan
    a[5] = np.nan
    arrays = {"action": a, "h": np.zeros((20, 9)), "K": np.eye(3)}
    out = clean_actions(arrays, "ep")
    assert len(out["action"]) == 18 and len(out["h"]) == 18 and out["K"].shape == (3, 3)
    assert out["action"][5].tolist() == [0, 0, 0, 1.0]
    with pytest.raises(CliError, match="no frame has an action"):
        clean_actions({"action": np.full((3, 4), np.nan)}, "ep")


def test_busy_machine_trains_with_the_cores_left(monkeypatch, capsys):
    from sgdapp.app.commands import train

    monkeypatch.setattr(train.os, "cpu_count", lambda: 2)
    monkeypatch.setattr(train, "busy_cores", lambda: 1.0)  # one other job on a 2-core machine
    assert train.choose_threads(None) == 1
    assert "machine busy" in capsys.readouterr().out
    assert train.choose_threads(2) == 2
    monkeypatch.setattr(train, "busy_cores", lambda: 3.0)
    assert train.choose_threads(None) == 1
    monkeypatch.setattr(train, "busy_cores", lambda: 0.2)
    assert train.choose_threads(None) is None
    monkeypatch.setattr(train.os, "cpu_count", lambda: 16)
    monkeypatch.setattr(train, "busy_cores", lambda: 4.2)
    assert train.choose_threads(None) == 12


def test_busy_cores_reads_what_the_cpus_do_now(monkeypatch, tmp_path):
    """From two /proc/stat samples, not the lagging load average."""
    from sgdapp.app import cpu_load

    samples = iter([
        "cpu  100 0 100 800 0 0 0 0 0 0\ncpu0 ...\n",
        "cpu  250 0 150 1000 0 0 0 0 0 0\ncpu0 ...\n",  # +200 busy of +400: half the CPUs
    ])
    stat = tmp_path / "stat"

    class FakeStat:
        def read_text(self):
            return next(samples)

    monkeypatch.setattr(cpu_load, "PROC_STAT", FakeStat())
    monkeypatch.setattr(cpu_load.os, "cpu_count", lambda: 2)
    monkeypatch.setattr(cpu_load.os, "getloadavg", lambda: (9.0, 9.0, 9.0))
    assert cpu_load.busy_cores(interval=0.0) == pytest.approx(1.0)
    monkeypatch.setattr(cpu_load, "PROC_STAT", stat)  # missing file: the load average
    assert cpu_load.busy_cores(interval=0.0) == 9.0


WORKSPACE = "0.22,-0.42,0.001,0.75,0.42,0.45"  # the dp3-crop benchmark's box (base frame)


def test_crop_flag_parses_into_a_box():
    from sgdapp.app.arg_types import crop_box

    assert crop_box(WORKSPACE) == ((0.22, -0.42, 0.001), (0.75, 0.42, 0.45))
    assert crop_box(" -1, -1,0, 1,1,1 ") == ((-1.0, -1.0, 0.0), (1.0, 1.0, 1.0))


@pytest.mark.parametrize(
    ("crop", "message"),
    [
        ("0,0,0,1,1", "crop needs 6 numbers"),
        ("0,0,0,1,1,1,1", "crop needs 6 numbers"),
        ("0,0,a,1,1,1", "is not 6 numbers"),
        ("nan,0,0,1,1,1", "is not finite"),
        ("0,0,0,1,inf,1", "is not finite"),
        ("0,1,0,1,-1,1", "not on y"),
        ("0,0,0.5,1,1,0.5", "not on z"),
    ],
)
def test_a_bad_crop_fails_before_anything_runs(tmp_path, dataset, capsys, crop, message):
    ckpt = tmp_path / "c"
    with pytest.raises(SystemExit) as exc:
        main(["train", str(dataset), "--out", str(ckpt), f"--crop={crop}"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "argument --crop" in err and message in err
    assert not ckpt.exists()


def test_a_crop_that_misses_the_scene_is_a_user_error_before_training(tmp_path, dataset, capsys):
    ckpt = tmp_path / "c"
    rc = main(
        [
            "train",
            str(dataset),
            "--out",
            str(ckpt),
            "--crop=5,5,5,6,6,6",
            "--steps",
            "2",
            "--points",
            "64",
            "--device",
            "cpu",
            "--threads",
            "1",
        ]
    )
    assert rc == 2
    err = capsys.readouterr().err
    assert "empty" in err and "--crop" in err and "5..6" in err
    assert not (ckpt / "manifest.json").exists()


def test_pixel_stride_is_checked_and_saved(dataset, tmp_path, capsys):
    ckpt = tmp_path / "ckpt"
    base = ["train", str(dataset), "--out", str(ckpt), "--preset", "dp3", "--steps", "2", "--batch", "8"]
    base += ["--points", "64", "--device", "cpu", "--threads", "1"]
    assert main([*base, "--pixel-stride", "0"]) == 2
    assert "--pixel-stride must be positive" in capsys.readouterr().err
    assert not ckpt.exists() or not (ckpt / "manifest.json").exists()
    assert main([*base, "--pixel-stride", "1"]) == 0
    assert "pixel stride 1" in capsys.readouterr().out
    assert json.loads((ckpt / "config.json").read_text())["sgp"]["pixel_stride"] == 1


def test_background_labels_are_checked_and_saved(dataset, tmp_path, capsys):
    ckpt = tmp_path / "ckpt"
    base = ["train", str(dataset), "--out", str(ckpt), "--steps", "2", "--batch", "8"]
    base += ["--points", "64", "--device", "cpu", "--threads", "1"]
    with pytest.raises(SystemExit):
        main([*base, "--background-labels", "0"])
    assert "object labels" in capsys.readouterr().err
    assert main([*base, "--background-labels", "1"]) == 0
    assert "labels [1] as background" in capsys.readouterr().out
    assert json.loads((ckpt / "config.json").read_text())["sgp"]["background_labels"] == [1]


def test_crop_is_saved_keys_the_cache_and_crops_at_inference(dataset, tmp_path, capsys):
    from sgdapp.app.training import prepare_frames, usable_entries
    from sgdapp.policy.config import SGPConfig
    from sgdapp.policy.errors import EmptyCloudError, PolicyError
    from sgdapp.policy.inference import Policy
    from sgdapp.policy.presets import make_config
    from sgdapp.policy.sgp import observation_cloud
    from sgdapp.recorder.dataset import Dataset
    from sgdapp.recorder.reader import EpisodeReader

    ckpt = tmp_path / "ckpt"
    assert (
        main(
            [
                "train",
                str(dataset),
                "--out",
                str(ckpt),
                "--preset",
                "dp3",
                "--crop",
                WORKSPACE,
                "--steps",
                "2",
                "--batch",
                "8",
                "--points",
                "64",
                "--device",
                "cpu",
                "--threads",
                "1",
            ]
        )
        == 0
    )
    out = capsys.readouterr().out
    assert "crop [0.22..0.75, -0.42..0.42, 0.001..0.45] m (base frame)" in out
    cfg = json.loads((ckpt / "config.json").read_text())["sgp"]
    assert cfg["crop_min"] == [0.22, -0.42, 0.001] and cfg["crop_max"] == [0.75, 0.42, 0.45]
    # eval and deploy load the policy through from_checkpoint: the crop comes back with it
    policy = Policy.from_checkpoint(ckpt, device="cpu")
    assert policy.cfg.sgp.crop_min == (0.22, -0.42, 0.001) and policy.cfg.sgp.crop_max == (0.75, 0.42, 0.45)
    with EpisodeReader(Dataset.open(dataset).episodes()[0].path) as ep:
        a = ep.load_arrays()
    obs = {"depth": a.depth[0], "labels": a.labels[0], "K": a.K, "T_base_camera": a.T_base_camera[0], "h": a.h[0]}
    assert np.all(np.isfinite(policy.act([obs])))
    # The same scene seen 0.5 m lower lies below the crop's z = 0.001: act refuses, while the
    # default +-1 m box would still keep it, so it is the checkpoint's crop that acts here.
    lowered = np.array(obs["T_base_camera"], np.float64)
    lowered[2, 3] -= 0.5
    low = {**obs, "T_base_camera": lowered}
    with pytest.raises(EmptyCloudError, match="crop") as exc:
        policy.act([low])
    assert isinstance(exc.value, PolicyError)
    default = SGPConfig(frame="base", sampling="uniform", n_points=64, n_objects=2)
    assert (
        len(
            observation_cloud(
                **{k: low[k] for k in ("depth", "labels", "K", "T_base_camera", "h")},
                cfg=default,
                rng=np.random.default_rng(0),
            ).points
        )
        == 64
    )
    # two crops never share a point-cloud cache
    entries = usable_entries(dataset)
    logs = []
    other = make_config("dp3")
    other.sgp.n_points = 64
    other.sgp.crop_min, other.sgp.crop_max = (0.22, -0.42, 0.0005), (0.75, 0.42, 0.45)
    prepare_frames(dataset, entries, other, 0, log=logs.append)
    assert not any("cached" in line for line in logs)
    same = make_config("dp3")
    same.sgp.n_points = 64
    same.sgp.crop_min, same.sgp.crop_max = (0.22, -0.42, 0.001), (0.75, 0.42, 0.45)
    logs.clear()
    prepare_frames(dataset, entries, same, 0, log=logs.append)
    assert any("cached" in line for line in logs)


def test_the_checkpoint_knows_its_task_and_other_tasks_are_refused(dataset, tmp_path, capsys):
    """A policy trained on push demos, run on pick-place by mistake, is a clear error (with
    --any-task the way to mean it); deploy without --task takes the checkpoint's own."""
    from sgdapp.app.errors import CliError
    from sgdapp.app.provenance import check_task
    from sgdapp.recorder.dataset import Dataset

    ckpt = tmp_path / "ckpt"
    assert main(["train", str(dataset), "--out", str(ckpt), "--steps", "2", "--batch", "8", "--points", "64",
                 "--device", "cpu", "--threads", "1"]) == 0
    record = json.loads((ckpt / "provenance.json").read_text())
    entries = Dataset.open(dataset).episodes()
    assert record["tasks"] == ["push"] and record["episodes"] == [e.id for e in entries]
    assert record["frames"] == sum(e.frames for e in entries) and record["dataset"] == str(dataset.resolve())
    capsys.readouterr()
    assert main(["eval", "--ckpt", str(ckpt), "--task", "pick-place", "--episodes", "1"]) == 2
    err = capsys.readouterr().err
    assert "trained on push demos, not pick-place" in err and "--any-task" in err
    assert main(["deploy", "--ckpt", str(ckpt), "--task", "pick-place", "--headless", "--mask", "oracle"]) == 2
    assert "trained on push demos" in capsys.readouterr().err
    check_task(ckpt, "pick-place", any_task=True)  # meant: allowed
    check_task(ckpt, "push")
    log = tmp_path / "log"
    assert main(["deploy", "--ckpt", str(ckpt), "--headless", "--mask", "oracle", "--max-steps", "2",
                 "--width", "64", "--height", "48", "--log", str(log)]) in (0, 1)  # 2 steps: no success
    assert [e.task for e in Dataset.open(log).entries] == ["push"]
    # a damaged record is an error; a checkpoint from before provenance was kept is not checked
    (ckpt / "provenance.json").write_text("[1, 2]")
    with pytest.raises(CliError, match="not a provenance record"):
        check_task(ckpt, "push")
    (ckpt / "provenance.json").unlink()
    check_task(ckpt, "pick-place")


def test_eval_record_and_deploy_logs_keep_what_the_policy_saw(dataset, tmp_path, capsys):
    """The real policy through `sgdapp eval --record` and `sgdapp deploy`: one cloud (in the
    reference frame, its points and categories), one frame and one chunk (the whole horizon) per
    policy call, one target per step, as mcap with the Foxglove schemas reads them;
    `--no-log-policy-view` leaves them out, `--no-log-policy-cloud` the clouds."""
    from sgdapp.policy.inference import Policy
    from sgdapp.recorder import channels as ch
    from sgdapp.recorder.dataset import Dataset
    from test_policy_view import decoded_policy_channels

    ckpt = tmp_path / "ckpt"
    assert main(["train", str(dataset), "--out", str(ckpt), "--steps", "2", "--batch", "8", "--points", "64",
                 "--device", "cpu", "--threads", "1"]) == 0
    cfg = Policy.from_checkpoint(ckpt, device="cpu").cfg
    steps = 5
    calls = len(range(0, steps, cfg.n_action_steps))
    runs = {
        "eval": ["eval", "--ckpt", str(ckpt), "--task", "push", "--episodes", "1", "--max-steps", str(steps),
                 "--record", str(tmp_path / "eval")],
        "deploy": ["deploy", "--ckpt", str(ckpt), "--headless", "--mask", "oracle", "--max-steps", str(steps),
                   "--width", "64", "--height", "48", "--log", str(tmp_path / "deploy")],
        "off": ["deploy", "--ckpt", str(ckpt), "--headless", "--mask", "oracle", "--max-steps", str(steps),
                "--width", "64", "--height", "48", "--log", str(tmp_path / "off"), "--no-log-policy-view"],
        "nocloud": ["eval", "--ckpt", str(ckpt), "--task", "push", "--episodes", "1", "--max-steps", str(steps),
                    "--record", str(tmp_path / "nocloud"), "--no-log-policy-cloud"],
    }
    for name, argv in runs.items():
        assert main(argv) == 0, capsys.readouterr().err
        (entry,) = Dataset.open(tmp_path / name).entries
        assert entry.frames == steps
        got = decoded_policy_channels(entry.path)
        if name == "off":
            assert got == {}
            continue
        if name == "nocloud":
            assert {k: len(v) for k, v in got.items()} == {"/policy/tf": calls, "/policy/chunk": calls,
                                                          "/policy/target": steps}
            continue
        assert {k: len(v) for k, v in got.items()} == {"/policy/cloud": calls, "/policy/tf": calls,
                                                      "/policy/chunk": calls, "/policy/target": steps}, name
        for (seq, cloud), (_, chunk) in zip(got["/policy/cloud"], got["/policy/chunk"], strict=True):
            assert seq % cfg.n_action_steps == 0 and cloud.frame_id == ch.REFERENCE_FRAME
            raw = np.frombuffer(cloud.data, np.uint8).reshape(-1, cloud.point_stride)
            assert len(raw) == cfg.sgp.n_points and raw[:, 12].max() < cfg.sgp.n_categories
            assert len(chunk.poses) == cfg.horizon
        assert [seq for seq, _ in got["/policy/target"]] == list(range(steps))


def test_set_changes_how_eval_and_deploy_use_a_checkpoint(dataset, tmp_path, capsys):
    """`--set n_action_steps=N` on eval and deploy: the policy is asked every N steps (counted in the
    deploy log's chunks), the eval report says how the checkpoint was used, and a field that only
    training can change is refused as a user error, not a traceback."""
    from sgdapp.recorder.dataset import Dataset
    from test_policy_view import decoded_policy_channels

    ckpt = tmp_path / "ckpt"
    assert main(["train", str(dataset), "--out", str(ckpt), "--steps", "2", "--batch", "8", "--points", "64",
                 "--device", "cpu", "--threads", "1"]) == 0
    steps, report = 6, tmp_path / "report.json"
    assert main(["eval", "--ckpt", str(ckpt), "--task", "push", "--episodes", "1", "--max-steps", str(steps),
                 "--set", "n_action_steps=2", "--set", "diffusion.inference_steps=4", "--out", str(report)]) == 0
    assert json.loads(report.read_text())["policy_use"] == {"n_action_steps": 2, "action_ensemble": "off",
                                                             "inference_steps": 4}
    assert main(["eval", "--ckpt", str(ckpt), "--task", "push", "--episodes", "1", "--max-steps", "2",
                 "--set", "n_action_steps=1", "--set", "action_ensemble=gripper", "--out", str(report)]) == 0
    assert json.loads(report.read_text())["policy_use"]["action_ensemble"] == "gripper"
    assert main(["eval", "--ckpt", str(ckpt), "--task", "push", "--episodes", "1", "--max-steps", "2",
                 "--set", "sgp.remember_occluded=true", "--set", "sgp.hidden_below=5", "--out", str(report)]) == 0
    use = json.loads(report.read_text())["policy_use"]
    assert (use["remember_occluded"], use["hidden_below"]) == (1, 5)
    for n in (1, 3):
        log = tmp_path / f"deploy{n}"
        assert main(["deploy", "--ckpt", str(ckpt), "--headless", "--mask", "oracle", "--max-steps", str(steps),
                     "--width", "64", "--height", "48", "--log", str(log), "--set", f"n_action_steps={n}"]) == 0
        (entry,) = Dataset.open(log).entries
        assert len(decoded_policy_channels(entry.path)["/policy/chunk"]) == len(range(0, steps, n))
    capsys.readouterr()
    for argv in (["eval", "--ckpt", str(ckpt), "--task", "push", "--episodes", "1"],
                 ["deploy", "--ckpt", str(ckpt), "--headless", "--mask", "oracle"]):
        for what in ("horizon=8", "sgp.n_points=32"):  # the memory's sgp fields only, not the cloud's
            assert main([*argv, "--set", what]) == 2
            err = capsys.readouterr().err
            assert "can change after training" in err and "Traceback" not in err


def test_every_entry_point_trains_the_same_default_length():
    """`sgdapp train`, the trainer's config and the TUI's train screen share one default, so a
    figure quoted for "the default recipe" is what each of them runs."""
    import inspect

    from sgdapp.app.commands.train import DEFAULT_STEPS
    from sgdapp.app.tui.train_screen import dataset_trainer
    from sgdapp.policy.train import TrainConfig

    assert DEFAULT_STEPS == TrainConfig().steps == inspect.signature(dataset_trainer).parameters["steps"].default
