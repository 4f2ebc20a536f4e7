"""Demonstrations from the states a policy visits (``collect --from-policy DIR``).

The policy drives the robot for a random number of steps; at its next rest in an attractor posture
(the task's own judgement, :meth:`CompoundPushEnv.attractor`) the scripted expert takes over from that
state and finishes the episode. Only the expert's part is recorded, labelled unit by unit from the
attractor it took over in, so the demonstration starts where the policy's own errors left the block
and the arm. This is DAgger's idea (Ross et al. 2011: train on the states the learner reaches, labelled
by the expert) in the form the unit-segmented data allows: the expert cannot label a step in the middle
of a unit, so it takes over at unit boundaries only. **(design choice, not in the paper; docs/policy.md)**
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import torch

from visuomotor.data.episodes import Episode
from visuomotor.encoders.base import ImageEncoder
from visuomotor.envs.compound_push import CompoundPushEnv
from visuomotor.envs.expert import ScriptedExpert
from visuomotor.envs.task_graph import UnitSegment
from visuomotor.policies.base import Policy


class ShiftedEncoder:
    """An encoder whose features carry a steady offset (normalised units, as the LSTM reads them): the
    policy's view of a scene whose points sit a little off, as a changed table colour moves them
    (docs/experiments/policy-history.md). The offset is set per episode; the images themselves are not changed."""

    def __init__(self, encoder: ImageEncoder) -> None:
        self.inner = encoder
        self.offset = torch.zeros(encoder.feature_dim)

    def encode(self, images: torch.Tensor) -> torch.Tensor:
        return self.inner.encode(images) + self.offset


class HandoverAgent:
    """A :class:`~visuomotor.policies.base.Policy` that is ``policy`` until the first attractor rest
    at or after step ``after``, then ``expert`` (taken over in that attractor). ``handover_step`` is the
    step of the first expert command, ``None`` while the policy still drives.

    With ``feature_shift > 0`` (an :class:`~visuomotor.policies.runner.AttractorPolicy` only) the
    policy sees its image features with one Gaussian offset per feature and episode (std
    ``feature_shift``, drawn from the episode's seed), so it visits the states a slightly misread scene
    leads to; the expert and the recording see the true scene."""

    def __init__(
        self, env: CompoundPushEnv, policy: Policy, expert: ScriptedExpert, after: int, feature_shift: float = 0.0
    ) -> None:
        if after < 1:
            raise ValueError(f"HandoverAgent: the policy must drive at least one step, got after={after}")
        if feature_shift < 0:
            raise ValueError(f"HandoverAgent: feature_shift must be >= 0, got {feature_shift}")
        self.env, self.policy, self.expert, self.after = env, policy, expert, int(after)
        self.feature_shift = float(feature_shift)
        self._shifted: ShiftedEncoder | None = None
        if self.feature_shift > 0:
            if not hasattr(policy, "encoder"):
                raise ValueError("HandoverAgent: feature_shift needs a policy that reads an image encoder")
            encoder = policy.encoder
            self._shifted = encoder if isinstance(encoder, ShiftedEncoder) else ShiftedEncoder(encoder)
            policy.encoder = self._shifted
        self.reset(0)

    def reset(self, seed: int) -> None:
        if self._shifted is not None:
            rng = np.random.default_rng([int(seed), 37])
            shift = rng.normal(0.0, self.feature_shift, self._shifted.offset.shape[0])
            self._shifted.offset = torch.from_numpy(shift.astype(np.float32))
        self.policy.reset(seed)
        self.expert.reset(seed)
        self.handover_step: int | None = None
        self.handover_state: str | None = None
        self._t = 0

    def act(self, observation: dict[str, np.ndarray]) -> np.ndarray:
        if self.handover_step is None and self._t >= self.after:
            state = self.env.attractor()
            if state is not None:
                self.expert.take_over(state)
                self.handover_step, self.handover_state = self._t, state
        agent = self.policy if self.handover_step is None else self.expert
        self._t += 1
        return agent.act(observation)

    def units(self, total_steps: int) -> list[UnitSegment]:
        """The expert's units, in the episode's steps (empty while the policy drives)."""
        if self.handover_step is None:
            return []
        h = self.handover_step
        return shift_units(self.expert.units(total_steps - h), h)


def shift_units(units: list[UnitSegment], by: int) -> list[UnitSegment]:
    """The same units ``by`` steps later (earlier when negative)."""
    return [replace(u, t_start=u.t_start + by, t_end=u.t_end + by) for u in units]


def trim_to_handover(episode: Episode, step: int) -> Episode:
    """The recorded episode from row ``step`` on (the expert's part), its units re-indexed from 0; the
    step is kept in ``reset_options["handover_step"]``."""
    return replace(
        episode,
        images=episode.images[step:],
        joints=episode.joints[step:],
        actions=episode.actions[step:],
        states=episode.states[step:],
        units=shift_units(episode.units or [], -step),
        reset_options={**episode.reset_options, "handover_step": int(step)},
    )
