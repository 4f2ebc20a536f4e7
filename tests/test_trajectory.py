import numpy as np

from visuomotor.envs import make_task_env
from visuomotor.envs.expert import ScriptedExpert
from visuomotor.runtime.trajectory import dtw_rmse, trajectory_rmse


class _Hold:
    """Commands the posture it started in, every step."""

    def reset(self, seed: int) -> None:
        self.q = None

    def act(self, observation):
        if self.q is None:
            self.q = np.asarray(observation["joints"], dtype=np.float32).copy()
        return self.q

    def units(self, total_steps: int):
        return []


def test_expert_against_itself_is_zero_and_holding_still_is_one():
    env = make_task_env("compound-push")
    try:
        same = trajectory_rmse(env, ScriptedExpert(env.unwrapped), seed=3, position=(0.0, 0.04))
        held = trajectory_rmse(env, _Hold(), seed=3, position=(0.0, 0.04))
    finally:
        env.close()
    assert same["policy_rmse_rad"] == 0.0 and same["ratio"] == 0.0 and same["dtw_ratio"] == 0.0
    assert same["hold_rmse_rad"] > 0.1  # the expert's episode moves the arm far from its start posture
    assert np.isclose(held["ratio"], 1.0, atol=1e-3) and np.isclose(held["dtw_ratio"], 1.0, atol=1e-3)
    assert held["policy_steps"] > held["expert_steps"]  # it never succeeds, so it runs to the time limit


def test_dtw_forgives_timing_but_not_the_path():
    t = np.linspace(0.0, 1.0, 60)[:, None]
    path = np.hstack([np.sin(3 * t), t**2])
    slow = np.hstack([np.sin(3 * t**1.5), (t**1.5) ** 2])  # the same path, other timing
    assert dtw_rmse(path, path) == 0.0
    assert dtw_rmse(slow, path) < 0.2 * np.sqrt(np.mean((slow - path) ** 2))
    line = np.hstack([t, np.zeros_like(t)])
    beside = np.hstack([t**2, np.full_like(t, 0.1)])  # other timing, 0.1 beside the path all along
    assert np.isclose(dtw_rmse(beside, line), 0.1 / np.sqrt(2), rtol=0.05)  # the offset stays
    assert dtw_rmse(line[::3], line) < 0.02  # a faster run of the same path
    assert np.isclose(dtw_rmse(np.repeat(line[:1], 200, axis=0), line), dtw_rmse(line[:1], line))
