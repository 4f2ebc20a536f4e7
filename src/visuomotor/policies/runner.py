"""Closed-loop generation with the attractor LSTM (Kase et al. 2019, sec. III-E; METHODS A5).

Each control tick: camera image -> encoder -> features; with the measured joints -> one LSTM step ->
predicted next joints -> command (the robot clamps it) -> next tick. The hidden state starts at the
start attractor and is carried across units. After every step the runner decodes which attractor the
hidden state is nearest to, or ``undefined`` when it is near none, so a run shows the pseudo state
machine it went through.
"""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import torch

from visuomotor.encoders import load_encoder
from visuomotor.encoders.base import ImageEncoder
from visuomotor.envs.task_graph import TaskGraph, UnitSegment
from visuomotor.policies.attractor_lstm import AttractorLSTM, AttractorLSTMConfig
from visuomotor.robot import UnsafeCommandError
from visuomotor.training.checkpoint import load_state_into, load_tensors, read_checkpoint_config

UNDEFINED = "undefined"


class AttractorDecoder:
    """Nearest learned attractor to a hidden state, or ``undefined`` beyond ``threshold``."""

    def __init__(self, attractors: np.ndarray, names: tuple[str, ...], threshold: float) -> None:
        self.attractors = np.asarray(attractors, dtype=np.float64)
        self.names = names
        self.threshold = float(threshold)

    def __call__(self, state: np.ndarray) -> tuple[str, float]:
        d = np.linalg.norm(self.attractors - np.asarray(state, dtype=np.float64)[None], axis=1)
        k = int(np.argmin(d))
        return (self.names[k] if d[k] <= self.threshold else UNDEFINED), float(d[k])


def collapse_states(states: list[str]) -> list[str]:
    """A per-step state list with consecutive repeats collapsed."""
    out: list[str] = []
    for s in states:
        if not out or out[-1] != s:
            out.append(s)
    return out


def units_from_states(states: list[str], graph: TaskGraph, start: str) -> list[UnitSegment]:
    """Units from a decoded state sequence: each passage between two attractor visits is one unit.

    A visit is a run of steps decoded as the same attractor; leaving it (through ``undefined`` or
    straight into another attractor) and arriving at the next visit is the unit from the first to the
    second state, named from the task graph (``A->B`` when the graph has no such unit). ``READY ->
    undefined -> READY`` is one ``push``.
    """
    visits: list[tuple[str, int, int]] = [(start, -1, -1)]  # (state, first step, last step)
    for t, s in enumerate(states):
        if s == UNDEFINED:
            continue
        name, first, last = visits[-1]
        if s == name and last == t - 1:
            visits[-1] = (name, first, t)
        else:
            visits.append((s, t, t))
    segments = []
    for (a, _, a_last), (b, b_first, _) in itertools.pairwise(visits):
        unit = next((u.name for u in graph.units if u.from_state == a and u.to_state == b), f"{a}->{b}")
        segments.append(UnitSegment(unit, a, b, a_last + 1, b_first + 1))
    return segments


class AttractorPolicy:
    """The closed-loop runner as a :class:`~visuomotor.policies.base.Policy`."""

    def __init__(
        self,
        encoder: ImageEncoder,
        model: AttractorLSTM,
        graph: TaskGraph,
        decoder: AttractorDecoder,
        max_step: float,
        stop_factor: float = 3.0,
    ) -> None:
        self.encoder, self.model, self.graph, self.decoder = encoder.eval(), model.eval(), graph, decoder
        # A low-temperature spatial softmax makes float32 denormals, which CPUs process very slowly.
        torch.set_flush_denormal(True)
        self.max_step, self.stop_factor = max_step, stop_factor
        self.start = graph.start_state
        self.reset(0)

    def reset(self, seed: int) -> None:
        idx = torch.tensor([self.model.state_index(self.start)])
        with torch.no_grad():
            self.hc = tuple(v.clone() for v in self.model.initial_state(idx))
        self.states: list[str] = []
        self.distances: list[float] = []
        self.hidden: list[np.ndarray] = []

    @torch.no_grad()
    def act(self, observation: dict[str, np.ndarray]) -> np.ndarray:
        image = torch.from_numpy(np.ascontiguousarray(observation["image"])).permute(2, 0, 1)[None]
        joints = torch.from_numpy(np.asarray(observation["joints"], dtype=np.float32))[None]
        x = torch.cat([self.encoder.encode(image), self.model.normalise_joints(joints)], dim=1)
        pred, self.hc = self.model.step(x, self.hc)
        command = self.model.denormalise_joints(pred[0, self.model.config.feature_dim :]).numpy()
        if not np.all(np.isfinite(command)):
            raise UnsafeCommandError(f"the policy predicted a non-finite command {command.tolist()}; robot stopped")
        jump = float(np.max(np.abs(command - joints[0].numpy())))
        if jump > self.stop_factor * self.max_step:
            raise UnsafeCommandError(
                f"the policy asked for a {jump:.3f} rad step (limit {self.stop_factor} x "
                f"{self.max_step} rad); robot stopped"
            )
        state = torch.cat(self.hc, dim=1)[0].numpy()
        name, dist = self.decoder(state)
        self.states.append(name)
        self.distances.append(dist)
        self.hidden.append(state)
        return command.astype(np.float32)

    def units(self, total_steps: int) -> list[UnitSegment]:
        return units_from_states(self.states, self.graph, self.start)

    def state_sequence(self) -> list[str]:
        """Decoded states with repeats collapsed, e.g. ``HOME undefined READY undefined READY ...``."""
        return collapse_states(self.states)


class EnsemblePolicy:
    """Several attractor policies driving one robot: each member encodes the image and steps its own
    LSTM on the measured joints, and the robot is sent the mean of their commands. The decoded state
    sequence is the first member's. Not the default: the members, reading one encoder, fail mostly in
    the same episodes (docs/experiments/policy-history.md)."""

    def __init__(self, members: list[AttractorPolicy]) -> None:
        if len(members) < 2:
            raise ValueError(f"an ensemble needs at least two policies, got {len(members)}")
        self.members = members

    def reset(self, seed: int) -> None:
        for member in self.members:
            member.reset(seed)

    def act(self, observation: dict[str, np.ndarray]) -> np.ndarray:
        return np.mean([member.act(observation) for member in self.members], axis=0).astype(np.float32)

    @property
    def states(self) -> list[str]:
        return self.members[0].states

    def units(self, total_steps: int) -> list[UnitSegment]:
        return self.members[0].units(total_steps)

    def state_sequence(self) -> list[str]:
        return self.members[0].state_sequence()


def load_policy_folder(folder: str | Path, max_step: float) -> AttractorPolicy:
    """Load a policy folder (``config.json``, ``model.safetensors``, ``encoder/``) without unpickling."""
    folder = Path(folder)
    doc = read_checkpoint_config(folder, "policy")
    model = AttractorLSTM(AttractorLSTMConfig(**doc["config"]))
    load_state_into(model, load_tensors(folder / "model.safetensors"), str(folder / "model.safetensors"))
    encoder = load_encoder(folder / "encoder")
    graph = TaskGraph.from_dict(doc["task_graph"])
    names = ("SHARED",) if model.config.constraint == "single" else model.config.states
    decoder = AttractorDecoder(model.attractors().detach().numpy(), names, doc["decoding"]["threshold"])
    return AttractorPolicy(encoder, model, graph, decoder, max_step)
