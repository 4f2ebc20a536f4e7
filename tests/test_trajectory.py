import numpy as np

from visuomotor.envs import make_task_env
from visuomotor.envs.expert import ScriptedExpert
from visuomotor.evaluation.trajectory import trajectory_rmse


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
    assert same["policy_rmse_rad"] == 0.0 and same["ratio"] == 0.0
    assert same["hold_rmse_rad"] > 0.1  # the expert's episode moves the arm far from its start posture
    assert np.isclose(held["ratio"], 1.0, atol=1e-3)
    assert held["policy_steps"] > held["expert_steps"]  # it never succeeds, so it runs to the time limit
