"""Shared fixtures: real environments (closed after use) and a small real dataset."""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest

import visuomotor  # noqa: F401  (registers the environments, sets MUJOCO_GL)
from visuomotor.data.episodes import EpisodeWriter
from visuomotor.envs import CompoundPushEnv, make_task_env
from visuomotor.envs.expert import ScriptedExpert
from visuomotor.runtime.rollout import rollout

# The robot servers and clients of the tests share a token file of their own, never the user's.
os.environ["VISUOMOTOR_ROBOT_TOKEN_FILE"] = str(Path(tempfile.mkdtemp(prefix="vm-token-")) / "robot_token")
os.environ.pop("VISUOMOTOR_ROBOT_TOKEN", None)

#: (condition, position): every unit of the graph appears, and 1, 2 and 3 pushes.
SMALL_PLAN = [
    ("trained", (0.0, 0.04)),
    ("trained", (0.0, 0.0)),
    ("trained", (-0.04, -0.04)),
    ("disturbed", (0.02, 0.02)),
]


@pytest.fixture
def env() -> Iterator[CompoundPushEnv]:
    e = CompoundPushEnv()
    yield e
    e.close()


@pytest.fixture(scope="session")
def small_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Four real expert demos written by the real writer."""
    out = tmp_path_factory.mktemp("data") / "small.h5"
    env = make_task_env()
    expert = ScriptedExpert(env.unwrapped)
    try:
        writer = EpisodeWriter(out, env.spec.id, {"image_size": 64}, 10.0, env.unwrapped.task_graph)
        for seed, (condition, position) in enumerate(SMALL_PLAN):
            result = rollout(env, expert, seed, {"condition": condition, "position": position}, record=True)
            assert result.success and result.episode is not None
            writer.append(result.episode)
        writer.close()
    finally:
        env.close()
    return out


@pytest.fixture(scope="session")
def small_encoder(small_dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A spatial encoder trained for one epoch on the small dataset (a real, if weak, encoder)."""
    from visuomotor.encoders.train import EncoderTrainConfig, train_encoder

    out = tmp_path_factory.mktemp("enc") / "spatial"
    train_encoder(
        EncoderTrainConfig(data=str(small_dataset), out=str(out), epochs=1, points=8, val_share=0.25), progress=False
    )
    return out


@pytest.fixture(scope="session")
def small_policy(small_dataset: Path, small_encoder: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An attractor LSTM trained for two epochs on the small dataset (real, if weak)."""
    from visuomotor.policies.train import PolicyTrainConfig, train_policy

    out = tmp_path_factory.mktemp("policy") / "lstm"
    train_policy(
        PolicyTrainConfig(
            data=str(small_dataset), encoder=str(small_encoder), out=str(out), epochs=2, hidden=16, val_share=0.25
        ),
        progress=False,
    )
    return out
