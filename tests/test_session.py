"""One whole session through the pilot: record two episodes by keyboard, mask, train, deploy.

Runs on the MuJoCo stand-in (`--robot sim`) and against the mock UR controller started as
`sgdapp mock-ur` in its own process (`--robot ur5e --host 127.0.0.1`), with small images and
a tiny training budget so both fit in well under a minute each.
"""

from __future__ import annotations

import shutil
import time

import numpy as np
import pytest
from sgdapp.app.deploy_session import DeployOptions, DeploySession
from sgdapp.app.hardware import RigSpec, build_rig
from sgdapp.app.masking import MaskOptions, MaskSession
from sgdapp.app.record_session import RecordSession
from sgdapp.app.tui.app import SgdApp
from sgdapp.app.tui.deploy_screen import DeployScreen
from sgdapp.app.tui.mask_screen import ClickableImage, MaskScreen
from sgdapp.app.tui.record_screen import RecordScreen
from sgdapp.app.tui.train_screen import TrainerJob, TrainScreen, dataset_trainer
from sgdapp.recorder.dataset import Dataset
from sgdapp.recorder.reader import EpisodeReader
from test_tui_support import fast_keys, wait_for  # noqa: F401

pytestmark = pytest.mark.timeout(240)
W, H = 128, 96
SIZE = (100, 40)


async def record_two(spec: RigSpec, root) -> list:
    """Two short keyboard episodes, both marked successful with `y`."""
    rig = build_rig(spec)
    session = RecordSession(rig, root, spec.task, episodes=2, max_steps=200, idle_hz=20.0)
    app = SgdApp(lambda: RecordScreen(session))

    def state():
        return session.snapshot.mode, session.snapshot.frame, session.snapshot.message

    try:
        async with app.run_test(size=SIZE) as pilot:
            await wait_for(pilot, lambda: session.snapshot.mode == "idle", what="record screen ready", state=state)
            for k, keys in enumerate((["up", "up", "w"], ["left", "left", "g"])):
                await pilot.press("enter")
                await wait_for(pilot, lambda: session.snapshot.mode == "recording" and session.snapshot.frame > 2,
                               what="recording", state=state)
                await pilot.press(*keys)
                await wait_for(pilot, lambda: session.snapshot.frame > 8, what="9 frames", state=state)
                await pilot.press("enter")
                await wait_for(pilot, lambda k=k: session.snapshot.mode == "idle" and len(session.ds.entries) == k + 1,
                               what=f"episode {k} written", state=state)
                await pilot.press("y")
                await wait_for(pilot, lambda k=k: session.ds.entries[k].success is True)
            await pilot.press("escape")
    finally:
        session.close()
        rig.close()
    entries = Dataset.open(root).episodes()
    assert len(entries) == 2 and all(e.frames > 8 for e in entries)
    with EpisodeReader(entries[0].path) as ep:
        a = ep.load_arrays(labels=False)
    # Each label is the jog's goal minus the measured TCP (what a policy's delta means), so the
    # goals the labels reach rise by the presses: two of +x, one of +z.
    goals = a.tcp[:, :3, 3] + a.action[:, :3]
    np.testing.assert_allclose(goals[-1] - goals[0], [0.02, 0.0, 0.01], atol=1e-3)
    return entries


def object_pixel(root) -> tuple[float, float]:
    """A pixel on object 1 of the first frame, from the stand-in renderer (the user's eyes)."""
    env_rig = build_rig(RigSpec(task="pick-place", width=W, height=H, realtime=False))
    try:
        from sgdapp.app.hardware import reset_scene

        reset_scene(env_rig.env, 0)
        lab = env_rig.camera.read().labels
    finally:
        env_rig.close()
    ys, xs = np.nonzero(lab == 1)
    i = np.argmin((xs - xs.mean()) ** 2 + (ys - ys.mean()) ** 2)
    return float(xs[i]), float(ys[i])


async def mask_all(root, options: MaskOptions, click: tuple[float, float] | None) -> None:
    session = MaskSession.open(root, options)
    app = SgdApp(lambda: MaskScreen(session))
    async with app.run_test(size=SIZE) as pilot:
        screen = app.screen
        await pilot.pause(0.1)
        if click is not None:
            view = screen.query_one("#image", ClickableImage)
            await pilot.click("#image", offset=view.fit.to_cell(*click))
        assert screen.labels is not None and (screen.labels == 1).any()
        await pilot.press("enter")
        await wait_for(pilot, lambda: screen.index == 1 and not screen.busy, what="first episode tracked")
        await pilot.press("enter")
        await wait_for(pilot, lambda: screen.done, what="all masked")
        await pilot.press("escape")
    for e in Dataset.open(root).episodes():
        with EpisodeReader(e.path) as ep:
            assert ep.metadata["labels"]["source"] == options.source
            assert (ep.load_arrays(labels=True).labels[-1] == 1).any()


async def train_tiny(root, out):
    trainer = dataset_trainer(root, out, steps=4, batch=4, device="cpu")
    app = SgdApp(lambda: TrainScreen(TrainerJob(trainer, "session")))
    async with app.run_test(size=SIZE) as pilot:
        screen = app.screen
        await wait_for(pilot, lambda: screen.state == "done", timeout=120, what="tiny training")
        assert screen.last.step == 4 and "steps/s" in str(screen.query_one("#stats").render())
        await pilot.press("escape")
    assert (out / "config.json").exists()
    return out


async def deploy_one(spec: RigSpec, ckpt, log, mask: str, click=None):
    from sgdapp.app.rollout import load_policy

    rig = build_rig(spec)
    session = DeploySession(rig, load_policy(str(ckpt), device="cpu"),
                            DeployOptions(task=spec.task, checkpoint=str(ckpt), mask=mask, max_steps=6, seed=0,
                                          log_dir=log))
    app = SgdApp(lambda: DeployScreen(session))
    try:
        async with app.run_test(size=SIZE) as pilot:
            screen = app.screen
            await wait_for(pilot, lambda: session.snapshot.mode == "mask" and screen._mask_for is not None)
            if click is not None:
                view = screen.query_one("#colour", ClickableImage)
                await pilot.click("#colour", offset=view.fit.to_cell(*click))
            await wait_for(pilot, lambda: screen.labels is not None and (screen.labels == 1).any())
            await pilot.press("enter")
            await wait_for(pilot, lambda: session.snapshot.mode in ("done", "error"), timeout=120, what="deployed")
            result = session.snapshot.result
            await pilot.press("escape")
    finally:
        session.close()
        rig.close()
    assert result is not None and result.error is None and result.steps == 6
    entries = Dataset.open(log).entries
    assert len(entries) == 1 and entries[0].frames == 6
    return result


async def test_whole_session_in_the_stand_in(tmp_path, capsys):
    spec = RigSpec(task="pick-place", width=W, height=H, realtime=True)
    root = tmp_path / "demos"
    await record_two(spec, root)
    click = object_pixel(root)
    clicked = tmp_path / "clicked"
    shutil.copytree(root, clicked)
    await mask_all(clicked, MaskOptions(segmenter="click"), click)
    await mask_all(root, MaskOptions(segmenter="oracle", tracker="oracle"), None)
    ckpt = await train_tiny(root, tmp_path / "ckpt")
    await deploy_one(RigSpec(task="pick-place", width=W, height=H, realtime=False), ckpt, tmp_path / "deploy",
                     mask="oracle")
    headless_deploy_and_wrong_model(ckpt, tmp_path)
    out = capsys.readouterr()
    assert "1/1 successful" in out.out or "0/1 successful" in out.out
    assert f"cannot load checkpoint {tmp_path / 'wrong'}" in out.err


def headless_deploy_and_wrong_model(ckpt, tmp_path) -> None:
    """`sgdapp deploy --headless` with the trained checkpoint, then with one of another architecture."""
    import re

    from sgdapp.app.cli import main as cli

    base = ["deploy", "--headless", "--mask", "oracle", "--max-steps", "3", "--width", str(W), "--height", str(H)]
    assert cli([*base, "--ckpt", str(ckpt), "--log", str(tmp_path / "cli-log")]) == 0
    entries = Dataset.open(tmp_path / "cli-log").entries
    assert len(entries) == 1 and entries[0].frames == 3 and entries[0].note == ""
    wrong = tmp_path / "wrong"
    shutil.copytree(ckpt, wrong)
    text = (wrong / "config.json").read_text()
    changed = re.sub(r'"down_dims": \[\s*128,', lambda m: m.group(0).replace("128", "512"), text)
    assert changed != text and len(changed) == len(text)  # same size: the manifest still matches
    (wrong / "config.json").write_text(changed)
    assert cli([*base, "--ckpt", str(wrong), "--log", str(tmp_path / "wrong-log")]) == 2
    assert not (tmp_path / "wrong-log").exists()  # refused before anything was opened or logged


@pytest.fixture
def mock_ur_process(tmp_path, start_mock_ur):
    """`sgdapp mock-ur` in its own process (MuJoCo backend); yields the ports."""
    return start_mock_ur(tmp_path)


async def test_whole_session_against_mock_ur(tmp_path, mock_ur_process):
    # Real arms keep the driver's 100 ms watchdog and 0.5 s stream timeout. A loaded 2-core test machine
    # can stall this process or the mock's for longer, which would halt the mock arm for reasons that have
    # nothing to do with the app, so the test allows the program's maximum (1 s) and a 3 s stream stall.
    spec = RigSpec(robot="ur5e", camera="sim", host="127.0.0.1", task="pick-place", width=W, height=H,
                   ports=mock_ur_process, watchdog=1.0, sync_timeout=3.0)
    root = tmp_path / "demos"
    t0 = time.monotonic()
    await record_two(spec, root)
    with EpisodeReader(Dataset.open(root).entries[0].path) as ep:
        assert ep.metadata["robot"] == "ur5e"
        tcp = ep.load_arrays(labels=False).tcp
    assert tcp[-1, 0, 3] - tcp[0, 0, 3] == pytest.approx(0.02, abs=0.006)  # the mock's arm really moved
    await mask_all(root, MaskOptions(segmenter="click"), object_pixel(root))
    ckpt = await train_tiny(root, tmp_path / "ckpt")
    await deploy_one(spec, ckpt, tmp_path / "deploy", mask="click", click=object_pixel(root))
    assert time.monotonic() - t0 < 200
