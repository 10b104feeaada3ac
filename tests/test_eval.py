"""Evaluation harness and the closed loop shared with deployment."""

import numpy as np
import pytest
from sgdapp.app.evaluation import EvalSettings, evaluate, standin_env, wilson_interval
from sgdapp.app.rollout import EpisodeSettings, OracleLabeler, run_episode
from sgdapp.app.seeds import EVAL_SEED_BASE, check_disjoint, eval_seeds, is_demo_seed
from sgdapp.drivers.interfaces import Action
from sgdapp.sim.env import SimConfig, SimEnv
from sgdapp.sim.experts import make_expert


@pytest.mark.parametrize("k, n, lo, hi", [
    (5, 10, 0.2366, 0.7634),
    (0, 50, 0.0, 0.0713),
    (20, 20, 0.8389, 1.0),
    (45, 50, 0.7864, 0.9565),
])
def test_wilson_interval_on_known_values(k, n, lo, hi):
    a, b = wilson_interval(k, n)
    assert a == pytest.approx(lo, abs=5e-4) and b == pytest.approx(hi, abs=5e-4)


def test_wilson_rejects_nonsense():
    with pytest.raises(ValueError):
        wilson_interval(1, 0)
    with pytest.raises(ValueError):
        wilson_interval(3, 2)


def test_eval_seeds_never_overlap_demo_seeds_or_each_other():
    a, b = eval_seeds(0, 500), eval_seeds(1, 500)
    assert not set(a) & set(b)
    assert all(not is_demo_seed(s) for s in a + b)
    assert min(a) >= EVAL_SEED_BASE
    check_disjoint(list(range(10)), a)
    with pytest.raises(ValueError):
        check_disjoint([a[3]], a)


class ZeroPolicy:
    """Always asks for no motion and an open gripper."""

    n_obs_steps = 2

    def reset(self):
        pass

    def act(self, history):
        assert len(history) == 2  # padded at the start of the episode
        return [Action(np.zeros(3), 0.0) for _ in range(3)]


class ExpertAsPolicy:
    """The scripted expert, fed through the deployment path one action at a time."""

    n_obs_steps = 1

    def __init__(self):
        self.env = None

    def reset(self):
        self.expert = make_expert(self.env)

    def act(self, history):
        return [self.expert.act(history[-1])]


def evaluate_standin(policy, settings, **hooks):
    env = standin_env(settings)
    try:
        return evaluate(env, policy, settings, **hooks)
    finally:
        env.close()


def test_a_policy_that_never_moves_scores_zero():
    report = evaluate_standin(ZeroPolicy(), EvalSettings(task="push", episodes=2, width=96, height=72))
    assert report.successes == 0 and report.success_rate == 0.0
    assert {"task", "episodes", "successes", "success_rate", "ci95_low", "ci95_high"} <= set(report.to_dict())
    assert all(r["steps"] == 200 for r in report.per_episode)  # ran to the time limit


def test_expert_actions_through_ruckig_and_servo_still_succeed():
    """The deploy path (chunk -> targets -> clamp -> Ruckig -> servo) reproduces the demos' motion."""
    policy = ExpertAsPolicy()

    def started(_seed, env):
        policy.env = env

    report = evaluate_standin(policy, EvalSettings(task="pick-place", episodes=3, width=96, height=72),
                              episode_started=started)
    assert report.successes == 3, report.per_episode
    assert all(r["steps_to_success"] for r in report.per_episode)


def test_a_nan_from_the_policy_stops_the_arm_and_fails_the_episode():
    env = SimEnv("push", SimConfig(width=96, height=72))
    first = env.reset(EVAL_SEED_BASE)

    class NaNPolicy(ZeroPolicy):
        def act(self, history):
            return [Action(np.array([np.nan, 0, 0]), 0.0)]

    q0 = env.robot.state().q
    res = run_episode(env, NaNPolicy(), OracleLabeler(), first, EpisodeSettings(max_steps=5))
    assert not res.success and "finite" in res.error and isinstance(res.fault, ValueError) and res.steps == 0
    for _ in range(50):
        env.robot.sync()
    assert np.abs(env.robot.state().q - q0).max() < 1e-3  # nothing moved
    env.close()


def test_workspace_clamp_keeps_a_wild_policy_inside_the_box():
    env = SimEnv("push", SimConfig(width=96, height=72))
    first = env.reset(EVAL_SEED_BASE + 1)

    class DownPolicy(ZeroPolicy):
        def act(self, history):
            return [Action(np.array([0.0, 0.0, -0.05]), 1.0) for _ in range(3)]  # straight into the table

    res = run_episode(env, DownPolicy(), OracleLabeler(), first, EpisodeSettings(max_steps=30))
    assert res.steps == 30 and res.error is None
    assert env.robot.state().tcp[2, 3] >= env.streamer_config.box.lo[2] - 0.003
    env.close()


def test_streaming_continues_while_a_slow_policy_thinks():
    """With the servo thread (a real arm's rig env) the arm is servoed every cycle while the policy thinks."""
    import time as _time

    from sgdapp.app.hardware import RigSpec, build_rig
    from sgdapp.app.rig_env import RigEnv

    rig = build_rig(RigSpec(task="push", width=96, height=72, realtime=False))
    env = RigEnv(rig, servo_thread=True)
    first = env.reset(EVAL_SEED_BASE + 2)
    synced = []
    real_sync = rig.robot.sync

    def counting_sync():
        synced.append(_time.perf_counter())
        return real_sync()

    rig.robot.sync = counting_sync

    class SlowPolicy(ZeroPolicy):
        calls = 0

        def act(self, history):
            n = len(synced)
            _time.sleep(0.15)  # longer than a UR watchdog
            self.calls += 1
            if self.calls == 2:  # mid-episode (before the first step the arm is held, not streamed)
                self.during = len(synced) - n
            return [Action(np.array([0.01, 0.0, 0.0]), 0.0) for _ in range(3)]

    policy = SlowPolicy()
    try:
        res = run_episode(env, policy, OracleLabeler(), first, EpisodeSettings(max_steps=6))
    finally:
        rig.close()
    assert res.steps == 6 and res.error is None and policy.calls == 2
    assert policy.during > 10  # the servo loop kept running through the 150 ms of thinking
    gaps = np.diff(synced)  # every cycle from the first step to the end of the episode
    assert gaps.max() < 0.1  # never starved for a watchdog period


def test_click_masks_in_the_loop_follow_the_oracle():
    """--masks click: simulated clicks, the click segmenter, then the tracker, every step."""
    from sgdapp.app.masking import ClickTrackLabeler, simulated_clicks

    env = SimEnv("pick-place", SimConfig())
    obs = env.reset(EVAL_SEED_BASE + 3)
    clicks = simulated_clicks(obs.labels, 2)
    assert [c.obj for c in clicks] == [1, 2]
    assert all(obs.labels[int(c.y), int(c.x)] == c.obj for c in clicks)  # inside each object
    labeler = ClickTrackLabeler(n_objects=2)
    ious = []

    def iou(a, b, k):
        return ((a == k) & (b == k)).sum() / max(((a == k) | (b == k)).sum(), 1)

    lab = labeler.first(obs)
    ious.append(iou(lab, obs.labels, 1))
    expert = make_expert(env)
    for _ in range(30):
        obs = env.step(expert.act(obs))
        lab = labeler.next(obs)
    ious.append(iou(lab, obs.labels, 1))
    assert min(ious) > 0.6, ious
    env.close()


class PoseRecorder(ZeroPolicy):
    """Keeps the extrinsics and the depth the policy was given."""

    def __init__(self):
        self.poses, self.depths = [], []

    def act(self, history):
        self.poses.append(history[-1].T_base_camera.copy())
        self.depths.append(history[-1].depth.copy())
        return [Action(np.zeros(3), 0.0) for _ in range(100)]


@pytest.mark.parametrize("calibrated", [True, False])
def test_uncalibrated_camera_moves_the_frames_but_not_the_extrinsics(calibrated):
    offset = (0.0, 0.0, 0.0, 0.0, 0.0, 15.0)
    policy = PoseRecorder()
    report = evaluate_standin(policy, EvalSettings(task="push", episodes=1, width=96, height=72,
                                                   camera_offset=offset, calibrated=calibrated))
    assert report.calibrated is calibrated
    env = SimEnv("push", SimConfig(width=96, height=72, camera_offset=offset))
    nominal = SimEnv("push", SimConfig(width=96, height=72))
    try:
        moved_pose, nominal_pose = env.camera.info.T_base_camera, nominal.camera.info.T_base_camera
        assert not np.allclose(moved_pose, nominal_pose, atol=1e-3)
        expected = moved_pose if calibrated else nominal_pose
        assert all(np.allclose(p, expected) for p in policy.poses)
        env.reset(report.seeds[0])
        nominal.reset(report.seeds[0])
        first = policy.depths[0]  # always what the moved camera sees
        assert np.allclose(first, env.camera.read().depth, atol=1e-4)
        assert not np.allclose(first, nominal.camera.read().depth, atol=1e-2)
    finally:
        env.close()
        nominal.close()


def test_uncalibrated_without_a_camera_offset_is_refused(tmp_path, capsys):
    from sgdapp.app.cli import main

    assert main(["eval", "--ckpt", str(tmp_path), "--task", "push", "--uncalibrated"]) == 2
    assert "--uncalibrated needs a --camera-offset" in capsys.readouterr().err


class FaultyPolicy(ZeroPolicy):
    """A software fault in the policy, as a corrupt checkpoint or a bug gives: not a task failure."""

    def act(self, history):
        raise RuntimeError("kernel exploded")


def test_eval_exits_non_zero_when_episodes_end_on_errors_and_still_writes_the_report(tmp_path, capsys, monkeypatch):
    import json

    import sgdapp.app.rollout as rollout
    from sgdapp.app.cli import main

    monkeypatch.setattr(rollout, "load_policy", lambda *a, **kw: FaultyPolicy())
    monkeypatch.setattr("sgdapp.app.provenance.trained_tasks", lambda ckpt: [])  # no weights needed
    ckpt, out = tmp_path / "ckpt", tmp_path / "report.json"
    ckpt.mkdir()
    assert main(["eval", "--ckpt", str(ckpt), "--task", "push", "--episodes", "2", "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert "2 of 2 episodes ended on an error" in err and "kernel exploded" in err
    rep = json.loads(out.read_text())
    assert rep["errors"] == 2 and rep["successes"] == 0
    assert all(e["error"] == "RuntimeError: kernel exploded" for e in rep["per_episode"])


def test_a_task_failure_is_not_an_error():
    report = evaluate_standin(ZeroPolicy(), EvalSettings(task="push", episodes=1, width=96, height=72))
    from sgdapp.app.evaluation import errors_exit

    assert report.errors == 0 and report.successes == 0 and errors_exit(report) == 0


class ViewingPolicy(ZeroPolicy):
    """ZeroPolicy with the optional `last_view` hook: a cloud and a horizon per call."""

    def __init__(self):
        self.calls = 0

    def act(self, history):
        self.calls += 1
        self.tcp = history[-1].tcp
        return super().act(history)

    def last_view(self):
        from sgdapp.app.rollout import PolicyView

        T = np.eye(4)
        T[:3, 3] = self.tcp[:3, 3]
        return PolicyView(points=np.full((8, 3), 0.01 * self.calls, np.float32), categories=np.arange(8) % 2,
                          T_base_reference=T, horizon=np.zeros((4, 4)))


@pytest.mark.parametrize("view_on", [True, False])
def test_eval_record_keeps_one_cloud_and_chunk_per_call_and_a_target_per_step(tmp_path, view_on):
    """`sgdapp eval --record`'s logger: what the policy saw at each call and the executed
    targets land on the right frames; `--no-log-policy-view` leaves them all out."""
    from sgdapp.app.eval_logging import EpisodeLogger, PolicyViewLog
    from sgdapp.recorder.reader import EpisodeReader

    logger = EpisodeLogger(tmp_path / "log", task="pick-place", checkpoint="fake",
                           policy_view=PolicyViewLog.from_flags(view_on))
    policy = ViewingPolicy()
    settings = EvalSettings(task="pick-place", episodes=1, width=64, height=48, loop=EpisodeSettings(max_steps=7))
    report = evaluate_standin(policy, settings, **logger.hooks())
    assert report.per_episode[0]["steps"] == 7 and policy.calls == 3  # chunks of 3: steps 0, 3, 6
    (entry,) = logger.entries
    with EpisodeReader(entry.path) as ep:
        assert len(ep) == 7 and ep.has_policy_view == view_on
        if not view_on:
            return
        steps = ep.policy_steps()
        assert [s.index for s in steps] == [0, 3, 6]
        assert [s.points[0, 0] for s in steps] == pytest.approx([0.01, 0.02, 0.03])
        arrs = ep.load_arrays(labels=False)
        for s in steps:
            np.testing.assert_allclose(s.T_base_reference[:3, 3], arrs.tcp[s.index, :3, 3], atol=1e-9)
            np.testing.assert_allclose(s.chunk[:, :3, 3], np.repeat(arrs.tcp[None, s.index, :3, 3], 4, 0), atol=1e-9)
        idx, targets = ep.targets()
        assert idx.tolist() == list(range(7))
        # a zero action holds the arm: each target is where the TCP was told to stay
        np.testing.assert_allclose(targets[:, :3, 3], arrs.tcp[:, :3, 3], atol=5e-3)


def test_a_policy_without_the_view_hook_still_logs_its_steps(tmp_path):
    from sgdapp.app.eval_logging import EpisodeLogger
    from sgdapp.recorder.reader import EpisodeReader

    logger = EpisodeLogger(tmp_path / "log", task="pick-place", checkpoint="fake")
    settings = EvalSettings(task="pick-place", episodes=1, width=64, height=48, loop=EpisodeSettings(max_steps=4))
    evaluate_standin(ZeroPolicy(), settings, **logger.hooks())
    with EpisodeReader(logger.entries[0].path) as ep:
        assert len(ep) == 4 and ep.policy_steps() == [] and len(ep.targets()[0]) == 4
