"""The flags of ``run`` and ``demo`` besides their configs' fields (imported only by those two commands:
their configs import torch)."""

from __future__ import annotations

import dataclasses
from typing import Annotated, Any, Literal

import tyro

from visuomotor.cli.typed import Alias, Options
from visuomotor.demo import DemoConfig
from visuomotor.runtime.robot_runner import RobotRunConfig


@dataclasses.dataclass
class RobotFlags(RobotRunConfig):
    """``run --robot``'s settings; its episodes are ``run``'s ``--episodes``."""

    episodes: Annotated[int, tyro.conf.Suppress] = 1


@dataclasses.dataclass
class RunOptions(Options):
    #: Write the results as JSON here.
    json: str | None = None
    #: Write a video of the first episode here.
    video: str | None = None
    #: No progress bar.
    quiet: bool = False
    #: Replace a finished --json results file (without it, run refuses to).
    overwrite: bool = False
    #: Drive this Robot (e.g. my_lab.arm:make_robot) instead of --task (docs/robot.md).
    robot: Annotated[str | None, tyro.conf.arg(metavar="MODULE:FACTORY")] = None
    #: A keyword for the robot's factory (VALUE as JSON, or a string); repeatable.
    robot_option: Annotated[tuple[str, ...], tyro.conf.UseAppendAction, tyro.conf.arg(metavar="KEY=VALUE")] = ()
    #: run --robot's folder: episodes.h5, results.json, live step logs.
    out: str | None = None
    on_robot: Annotated[RobotFlags, tyro.conf.arg(name="")] = dataclasses.field(default_factory=RobotFlags)

    def robot_config(self, episodes: int) -> RobotRunConfig:
        fields = {f.name: getattr(self.on_robot, f.name) for f in dataclasses.fields(RobotRunConfig)}
        return RobotRunConfig(**{**fields, "episodes": episodes})


@dataclasses.dataclass
class DemoFlags(DemoConfig):
    """``demo``'s settings as given; the stage sections come from the preset (``--preset FILE.json``) or
    the ``--config`` file. :meth:`config` resolves them."""

    collect: Annotated[dict[str, Any], tyro.conf.Suppress] = dataclasses.field(default_factory=dict)
    encoder: Annotated[dict[str, Any], tyro.conf.Suppress] = dataclasses.field(default_factory=dict)
    policy: Annotated[dict[str, Any], tyro.conf.Suppress] = dataclasses.field(default_factory=dict)
    evaluate: Annotated[dict[str, Any], tyro.conf.Suppress] = dataclasses.field(default_factory=dict)

    def __post_init__(self) -> None:
        """Nothing resolved here: the flags' defaults must not carry a preset's sections into another."""

    def config(self) -> DemoConfig:
        return DemoConfig(**{f.name: getattr(self, f.name) for f in dataclasses.fields(DemoConfig)})


@dataclasses.dataclass
class DemoOptions(Options):
    #: attractor: the multiple-attractor LSTM (Kase et al.); spatial-rl: spatial features + trajectory RL
    #: (Finn et al.; its folder defaults to runs/demo_rl).
    pipeline: Literal["attractor", "spatial-rl"] = "attractor"


#: ``--position X,Y`` as the README spells it (the generated flag takes ``X Y``).
RUN_ALIASES = (Alias("--position", ("--position",), split=","),)
