import numpy as np
import pytest

from visuomotor.envs.kinematics import IKError, forward_kinematics, inverse_kinematics


@pytest.mark.parametrize("tip", [(0.0, -0.11, 0.12), (0.08, 0.05, 0.02), (-0.08, -0.06, 0.085), (0.0, 0.13, 0.02)])
def test_ik_then_fk_returns_the_target(tip):
    q = inverse_kinematics(np.array(tip))
    assert np.allclose(forward_kinematics(q), tip, atol=1e-9)
    # Paddle square to the table: last link vertical, roll undoing the yaw.
    assert q[1] + q[2] + q[3] == pytest.approx(-np.pi / 2)
    assert q[4] == pytest.approx(q[0])


def test_ik_matches_mujoco(env):
    q = inverse_kinematics(np.array([0.05, 0.02, 0.03]))
    env.reset(seed=0)
    env.set_state(env.get_state())
    import mujoco

    env.data.qpos[env._arm_qpos] = q
    mujoco.mj_forward(env.model, env.data)
    assert np.allclose(env.tip(), [0.05, 0.02, 0.03], atol=1e-6)


def test_unreachable_target_raises():
    with pytest.raises(IKError, match="out of the arm's reach"):
        inverse_kinematics(np.array([0.0, 0.5, 0.02]))
