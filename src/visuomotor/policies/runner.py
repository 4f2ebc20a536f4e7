"""Closed-loop generation with the attractor LSTM (Kase et al. 2019, sec. III-E; docs/methods.md A5).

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
from visuomotor.training.checkpoint import (
    CheckpointError,
    build_and_load,
    file_sha256,
    read_checkpoint_config,
    retire_fields,
    typed_config,
)

#: Model options removed after commit f1b886c, with the value a policy folder written before stores for them.
RETIRED_MODEL_FIELDS = {"arrival_weight": 0.0}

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
        segments.append(UnitSegment(graph.unit_between(a, b), a, b, a_last + 1, b_first + 1))
    return segments


class AttractorPolicy:
    """The closed-loop runner as a :class:`~visuomotor.policies.base.Policy`."""

    def __init__(
        self,
        encoder: ImageEncoder,
        model: AttractorLSTM,
        graph: TaskGraph,
        decoder: AttractorDecoder,
        max_step: float | np.ndarray,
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
            h, c = self.model.initial_state(idx)
            self.hc = (h.clone(), c.clone())
        self.states: list[str] = []
        self.distances: list[float] = []
        self.hidden: list[np.ndarray] = []

    def set_state(self, state: str) -> None:
        """Put the hidden state at ``state``'s attractor (its learned initial state), as after a unit that
        ended there (the vision probe)."""
        idx = torch.tensor([self.model.state_index(state)])
        with torch.no_grad():
            h, c = self.model.initial_state(idx)
            self.hc = (h.clone(), c.clone())

    @torch.no_grad()
    def act(self, observation: dict[str, np.ndarray]) -> np.ndarray:
        image = torch.from_numpy(np.ascontiguousarray(observation["image"])).permute(2, 0, 1)[None]
        joints = torch.from_numpy(np.asarray(observation["joints"], dtype=np.float32))[None]
        x = torch.cat([self.encoder.encode(image), self.model.normalise_joints(joints)], dim=1)
        pred, self.hc = self.model.step(x, self.hc)
        command = self.model.denormalise_joints(pred[0, self.model.config.feature_dim :]).numpy()
        if not np.all(np.isfinite(command)):
            raise UnsafeCommandError(f"the policy predicted a non-finite command {command.tolist()}; robot stopped")
        if np.ndim(self.max_step) == 0:
            jump = float(np.max(np.abs(command - joints[0].numpy())))
            if jump > self.stop_factor * self.max_step:
                raise UnsafeCommandError(
                    f"the policy asked for a {jump:.3f} rad step (limit {self.stop_factor} x "
                    f"{self.max_step} rad); robot stopped"
                )
        else:  # one bound per entry (a Cartesian robot: metres for the gripper, none for the fingers)
            ratio = np.abs(command - joints[0].numpy()) / self.max_step
            if np.any(ratio > self.stop_factor):
                bound = np.asarray(self.max_step).tolist()
                raise UnsafeCommandError(
                    f"the policy asked for {float(np.max(ratio)):.2f} x its step bound {bound} "
                    f"(limit {self.stop_factor}); robot stopped"
                )
        state = torch.cat(self.hc, dim=1)[0].numpy()
        name, dist = self.decoder(state)
        self.states.append(name)
        self.distances.append(dist)
        self.hidden.append(state)
        return command.astype(np.float32)

    def units(self, total_steps: int) -> list[UnitSegment]:
        return units_from_states(self.states, self.graph, self.start)

    def check_fits(self, joints: int, graph: TaskGraph | None, image_size: int | None, where: str) -> None:
        """Refuse (``ValueError``) a robot or task this policy was not trained for: another joint (or
        proprioceptive) count, another task graph (its name, states and units), another camera size."""
        trained = self.model.config.joint_dim
        if joints != trained:
            raise ValueError(
                f"the policy was trained on {trained} joints, {where} has {joints}: a policy of another robot or task"
            )
        if graph is not None:
            mine = (
                self.graph.name,
                set(self.graph.states),
                {(u.name, u.from_state, u.to_state) for u in self.graph.units},
            )
            theirs = (graph.name, set(graph.states), {(u.name, u.from_state, u.to_state) for u in graph.units})
            if mine != theirs:
                raise ValueError(
                    f"the policy was trained for task graph {self.graph.name!r} (units {list(self.graph.unit_names)}), "
                    f"{where} is {graph.name!r} (units {list(graph.unit_names)}): a policy of another task"
                )
        if image_size is not None and image_size != self.encoder.image_size:
            raise ValueError(
                f"the policy's encoder takes {self.encoder.image_size}-pixel images, {where} gives {image_size}"
            )

    def state_sequence(self) -> list[str]:
        """Decoded states with repeats collapsed, e.g. ``HOME undefined READY undefined READY ...``."""
        return collapse_states(self.states)


def load_policy_folder(folder: str | Path, max_step: float | np.ndarray) -> AttractorPolicy:
    """Load a policy folder (``config.json``, ``model.safetensors``, ``encoder/``) without unpickling."""
    folder = Path(folder)
    doc = read_checkpoint_config(folder, "policy")
    config = retire_fields(doc["config"], RETIRED_MODEL_FIELDS, str(folder / "config.json"))
    expected = doc.get("encoder_sha256")  # folders written before fingerprints hold none
    if expected is not None and file_sha256(folder / "encoder" / "model.safetensors") != expected:
        raise CheckpointError(
            f"{folder / 'encoder'}: not the encoder this policy was trained with (its weights changed since); "
            "restore it or retrain the policy"
        )
    expected = doc.get("encoder_config_sha256")  # folders written before it hold none
    if expected is not None and file_sha256(folder / "encoder" / "config.json") != expected:
        raise CheckpointError(
            f"{folder / 'encoder' / 'config.json'}: not the encoder configuration this policy was trained with "
            "(it changed since); restore it or retrain the policy"
        )
    model_config = typed_config(AttractorLSTMConfig, config, str(folder / "config.json"))
    model = build_and_load(lambda: AttractorLSTM(model_config), folder / "model.safetensors")
    encoder = load_encoder(folder / "encoder")
    try:
        graph = TaskGraph.from_dict(doc["task_graph"])
        threshold = float(doc["decoding"]["threshold"])
    except (KeyError, TypeError, ValueError) as exc:
        raise CheckpointError(f"{folder / 'config.json'}: missing or malformed task_graph or decoding ({exc})") from exc
    names = ("SHARED",) if model.config.constraint == "single" else model.config.states
    if not 0 < threshold < float("inf"):  # NaN would decode every state as undefined, silently
        raise CheckpointError(f"{folder / 'config.json'}: decoding threshold {threshold} is not a positive number")
    decoder = AttractorDecoder(model.attractors().detach().numpy(), names, threshold)
    return AttractorPolicy(encoder, model, graph, decoder, max_step)
