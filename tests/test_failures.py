"""Failure classes from synthetic traces whose story is known, step by step."""

from __future__ import annotations

import numpy as np
import pytest
from sgdapp.app.failures import EpisodeTrace, classify_failure, count_failures, episode_geometry, success_by_distance

TABLE = 0.02  # the object's centre height at rest


def trace(rows):
    """rows of (tcp z, gripper command, object z, tcp x); x moves the TCP sideways."""
    t = EpisodeTrace()
    for tz, g, oz, tx in rows:
        t.add([0.45 + tx, 0.0, tz], g, [0.45, 0.0, oz])
    return t


def still(n, tz=0.1, g=0.0, oz=TABLE):
    return [(tz, g, oz, 0.0)] * n


def test_error_wins_over_everything():
    assert classify_failure(trace(still(5)), grasping=True, error="RobotError: lost") == "error"


def test_never_closed_hovering_open_beside_the_object():
    rows = [(0.1 - 0.004 * i, 0.0, TABLE, 0.0) for i in range(20)] + still(30, tz=0.02)
    assert classify_failure(trace(rows), grasping=True) == "never_closed"


def test_closed_on_nothing_in_the_air():
    rows = still(10, tz=0.1) + still(10, tz=0.1, g=1.0) + still(10, tz=0.02, g=0.0)
    assert classify_failure(trace(rows), grasping=True) == "closed_on_nothing"


def test_dropped_while_still_closed():
    lift = [(0.02 + 0.01 * i, 1.0, TABLE + 0.01 * i, 0.0) for i in range(10)]
    fall = still(10, tz=0.12, g=1.0, oz=TABLE)
    assert classify_failure(trace(still(5, tz=0.02, g=1.0) + lift + fall), grasping=True) == "dropped"


def test_set_down_held_when_the_closed_hand_came_down_with_it():
    """Carried up, then lowered to the table again without opening: the hand, not gravity, put it
    there (MetaWorld pick-place-wall's policies that ignore a goal in the air)."""
    lift = [(0.02 + 0.01 * i, 1.0, TABLE + 0.01 * i, 0.0) for i in range(10)]
    lower = [(0.11 - 0.01 * i, 1.0, TABLE + 0.09 - 0.01 * i, 0.0) for i in range(10)]
    t = trace(still(5, tz=0.02, g=1.0) + lift + lower + still(5, tz=0.02, g=1.0))
    assert classify_failure(t, grasping=True) == "set_down_held"


def test_placed_outside_when_the_policy_opened():
    lift = [(0.02 + 0.01 * i, 1.0, TABLE + 0.01 * i, 0.0) for i in range(10)]
    release = [(0.12, 0.0, TABLE + 0.09, 0.0), *still(10, tz=0.12, g=0.0, oz=TABLE)]
    assert classify_failure(trace(lift + release), grasping=True) == "placed_outside"


def test_carrying_at_the_time_limit_moving_or_stalled():
    lift = [(0.02 + 0.01 * i, 1.0, TABLE + 0.01 * i, 0.0) for i in range(10)]
    wander = [(0.12, 1.0, TABLE + 0.1, 0.01 * i) for i in range(12)]
    assert classify_failure(trace(lift + wander), grasping=True) == "timed_out_moving"
    assert classify_failure(trace(lift + still(12, tz=0.12, g=1.0, oz=TABLE + 0.1)), grasping=True) == "stalled"


@pytest.mark.parametrize(("obj_moves", "tcp_moves", "want"), [
    (False, True, "never_touched"), (True, True, "timed_out_moving"), (True, False, "stalled")])
def test_pushing_tasks(obj_moves, tcp_moves, want):
    t = EpisodeTrace()
    for i in range(20):
        tcp_x = 0.4 + (0.005 * i if tcp_moves else 0.0)
        t.add([tcp_x, 0.0, 0.03], 1.0, [0.45 + (0.003 * i if obj_moves else 0), 0, TABLE])
    assert classify_failure(t, grasping=False) == want


def test_a_pushed_object_the_hand_went_on_without_is_left_behind():
    """Slid with the hand for 10 steps, then lost: the object lies still while the TCP goes on (or
    stops well away from it). Held against the TCP to the end, it is not left behind."""
    def episode(tcp_after):
        t = EpisodeTrace()
        for i in range(10):
            t.add([0.40 + 0.005 * i, 0.0, 0.03], 0.0, [0.45 + 0.005 * i, 0.0, TABLE])
        for x in tcp_after:
            t.add([x, 0.0, 0.03], 0.0, [0.495, 0.0, TABLE])
        return t

    assert classify_failure(episode([0.45 + 0.01 * i for i in range(15)]), grasping=False) == "left_behind"
    assert classify_failure(episode([0.60] * 15), grasping=False) == "left_behind"
    assert classify_failure(episode([0.47] * 15), grasping=False) == "stalled"  # still at the object
    assert classify_failure(episode([0.45 + 0.01 * i for i in range(5)]), grasping=False) == "timed_out_moving"


def test_counts_skip_successes_and_keep_the_class_order():
    assert count_failures([None, "dropped", "never_closed", None, "dropped"]) == {"never_closed": 1, "dropped": 2}
    assert list(count_failures(["stalled", "error"])) == ["error", "stalled"]


class _Still:
    """No motion; the gripper held open or closed."""

    n_obs_steps = 1

    def __init__(self, gripper: float) -> None:
        self.gripper = gripper

    def reset(self) -> None:
        pass

    def act(self, history):
        import numpy as np
        from sgdapp.drivers.interfaces import Action

        return [Action(np.zeros(3), self.gripper)]


@pytest.mark.parametrize(("task", "gripper", "want"), [
    ("pick-place", 0.0, "never_closed"), ("pick-place", 1.0, "closed_on_nothing"), ("push", 0.0, "never_touched")])
def test_eval_reports_why_episodes_failed(task, gripper, want):
    """Through the one evaluation harness on the stand-in: the classes land in each episode's report
    and in the report's counts."""
    from sgdapp.app.evaluation import EvalSettings, evaluate, standin_env
    from sgdapp.app.rollout import EpisodeSettings

    settings = EvalSettings(task=task, episodes=2, seed=99, width=64, height=48, loop=EpisodeSettings(max_steps=12))
    env = standin_env(settings)
    try:
        report = evaluate(env, _Still(gripper), settings)
    finally:
        env.close()
    assert report.successes == 0
    assert [e["failure"] for e in report.per_episode] == [want, want]
    assert report.failures == {want: 2}
    # Where: the object never moved, so it ended where it started, as far from the goal as it began;
    # and the distance is the one between the scene's own object and goal (rebuilt from its seed).
    for e in report.per_episode:
        g = e["geometry"]
        assert g["object_end"] == pytest.approx(g["object_start"], abs=2e-3)
        assert g["end_to_goal"] == pytest.approx(g["start_to_goal"], abs=2e-3)
        env = standin_env(settings)
        try:
            env.reset(e["seed"])
            want_d = float(np.linalg.norm(env.object_pos()[:2] - env.goal_pos()[:2]))
        finally:
            env.close()
        assert g["start_to_goal"] == pytest.approx(want_d, abs=1e-3)
        assert want_d >= env.task.min_separation - 1e-6
    assert sum(b["episodes"] for b in report.by_distance) == 2 and all(b["successes"] == 0 for b in report.by_distance)


def test_episode_geometry_of_a_push_that_stopped_short():
    """A puck pushed 0.2 m along x towards a goal 0.5 m away, then left: it started 0.5 m from the
    goal, came closest (and ended) 0.3 m from it; the hand ended 0.06 m behind it."""
    t = EpisodeTrace()
    for i in range(21):
        t.add([0.34 + 0.01 * i, 0.0, 0.03], 1.0, [0.40 + 0.01 * i, 0.0, 0.02])
    g = episode_geometry(t, np.array([0.9, 0.0, 0.0]))
    assert g["object_start"] == pytest.approx([0.40, 0.0, 0.02]) and g["object_end"] == pytest.approx([0.60, 0.0, 0.02])
    assert g["tcp_end"] == pytest.approx([0.54, 0.0, 0.03])
    assert (g["start_to_goal"], g["closest_to_goal"], g["end_to_goal"]) == pytest.approx((0.5, 0.3, 0.3))
    assert "goal" not in episode_geometry(t) and episode_geometry(EpisodeTrace()) is None


def test_success_by_distance_bands():
    eps = [{"success": True, "geometry": {"start_to_goal": 0.05}},
           {"success": False, "geometry": {"start_to_goal": 0.35}},
           {"success": True, "geometry": {"start_to_goal": 0.31}},
           {"success": False, "geometry": None}, {"success": True}]
    assert success_by_distance(eps) == [{"from": 0.0, "to": 0.1, "successes": 1, "episodes": 1},
                                        {"from": 0.3, "to": 0.4, "successes": 1, "episodes": 2}]
    assert success_by_distance([{"success": True}]) == []
