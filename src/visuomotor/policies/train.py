"""``visuomotor train-policy``: train the attractor LSTM on labelled unit segments (docs/methods.md A3-A4).

Image features are computed once per dataset with the (frozen) encoder, not per epoch. Each unit
segment becomes one sequence: inputs ``x[t_start .. t_end - 1]``, targets ``x[t_start + 1 .. t_end]``
(row ``t_end`` is the attractor posture the unit reached). ``--whole-episodes`` trains on whole
demonstrations instead (no segmentation, no constraint). Full BPTT per sequence, padded batches with
masks, a validation split by demo, the best checkpoint by validation loss.
"""

from __future__ import annotations

import hashlib
import math
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

from visuomotor.data.episodes import DatasetError, EpisodeDataset, check_units
from visuomotor.encoders import load_encoder
from visuomotor.encoders.base import ImageEncoder
from visuomotor.encoders.train import split_demos
from visuomotor.envs.task_graph import TaskGraph
from visuomotor.policies.attractor_lstm import (
    CONSTRAINTS,
    AttractorLSTM,
    AttractorLSTMConfig,
    Constraint,
    boundary_states,
)
from visuomotor.training.checkpoint import file_sha256, save_checkpoint
from visuomotor.training.loop import TrainConfig, fit, one_torch_thread

ENCODER_FILES = ("config.json", "model.safetensors", "keypoints.json")


@dataclass
class PolicyTrainConfig:
    """Everything ``train-policy`` needs; saved in the policy's ``config.json``."""

    #: The episode file (.h5) of labelled demonstrations.
    data: str
    #: The trained encoder's folder (its features are the network's image input; copied into ``out``).
    encoder: str
    #: The policy folder to write.
    out: str
    #: The unit-boundary constraint (docs/methods.md A4): ``multi``, one attractor per state between
    #: units; ``single``, one for them all (the paper's baseline); ``none``.
    constraint: Constraint = "multi"
    #: Train on whole demos, no segmentation and no constraint (the paper's whole-episode baseline).
    whole_episodes: bool = False
    #: Whole demos with the state carried across units and the constraint at each boundary; off: each
    #: unit its own sequence, started from its initial state.
    chain: bool = True
    #: Drop the steps where the demonstrator holds still (:func:`drop_holds`: they teach the network to stall).
    drop_holds: bool = True
    #: Rows of rest appended to every demo's last unit: copies of its final row, the arm at rest where the
    #: demo ended (HOME, the block in the goal). Without them the network never sees the arm *stay* at
    #: HOME and stops short of it or goes on into ``approach``. 0 = off.
    rest_steps: int = 10
    #: Where the rows of rest hold the arm: ``"last"``, the demo's final recorded posture; ``"start"``,
    #: the posture the demos start from (the start state's, e.g. HOME: the median first row of the demos
    #: that begin there). A demo ends on the first step that counts as success, at the edge of HOME's
    #: tolerance, so ``"last"`` teaches the policy to stop at that edge.
    rest_posture: Literal["last", "start"] = "start"
    #: The constraint's weight (the model's own default, so there is one number).
    lam: float = AttractorLSTMConfig.lam
    #: LSTM hidden units.
    hidden: int = 64
    #: Passes over the training sequences.
    epochs: int = 300
    #: Sequences per batch.
    batch_size: int = 8
    #: Adam's learning rate at the start of the schedule.
    lr: float = 6e-3
    #: ``cosine``: the rate decays to 2% of ``lr`` over the epochs; ``constant``.
    lr_schedule: Literal["constant", "cosine"] = "cosine"
    #: ``"last"``: keep the final epoch's weights (the cosine schedule ends at 2% of the rate); ``"best"``:
    #: the epoch with the lowest validation loss. The validation loss is measured with the measured image
    #: features and did not predict closed-loop success.
    keep: Literal["last", "best"] = "last"
    #: Replace a finished policy already in ``out`` (otherwise refused, so nothing is lost by accident).
    overwrite: bool = False
    #: A task graph JSON file to train with instead of the data file's own (its units are checked against it).
    task_graph: str | None = None
    #: Save the weights every N epochs as ``train_state/epoch_NNNN.safetensors`` (0: none).
    snapshot_every: int = 0
    #: The seed of the weights, the validation split, the batches and their noise.
    seed: int = 0
    #: Share of the demos (whole demos) held out for the validation loss.
    val_share: float = 0.1
    #: Measure the validation loss every N epochs and at the last (an unrolled forward pass costs about
    #: a quarter of an epoch; with ``keep="best"``: the best of the epochs measured).
    val_every: int = 10
    #: Training only: noise (std, normalised units) on the fed-back joint inputs, so the network learns
    #: to steer back from states off the demonstrations.
    input_noise: float = 0.02
    #: Training only: the chance per step that the image features entering the network freeze at their
    #: last value for the next ``feature_hold_steps`` steps (the targets stay measured). See
    #: :func:`hold_spans`; 0 = off.
    feature_hold: float = 0.1
    #: How many steps a feature hold lasts: uniform between these two.
    feature_hold_steps: tuple[int, int] = (5, 20)

    def __post_init__(self) -> None:
        self.feature_hold_steps = (int(self.feature_hold_steps[0]), int(self.feature_hold_steps[1]))
        if not 0.0 <= self.feature_hold < 1.0:
            raise ValueError(f"PolicyTrainConfig.feature_hold must lie in [0, 1), got {self.feature_hold}")
        lo, hi = self.feature_hold_steps
        if lo < 1 or hi < lo:
            raise ValueError(f"PolicyTrainConfig.feature_hold_steps must be (lo >= 1, hi >= lo), got {(lo, hi)}")
        if self.constraint not in CONSTRAINTS:
            raise ValueError(
                f"PolicyTrainConfig.constraint must be one of {list(CONSTRAINTS)}, got {self.constraint!r}"
            )
        if self.rest_steps < 0:
            raise ValueError(f"PolicyTrainConfig.rest_steps must be >= 0, got {self.rest_steps}")
        if self.rest_posture not in ("last", "start"):
            raise ValueError(f"PolicyTrainConfig.rest_posture must be 'last' or 'start', got {self.rest_posture!r}")
        if self.batch_size < 1:
            raise ValueError(f"PolicyTrainConfig.batch_size must be >= 1, got {self.batch_size}")
        for name in ("input_noise", "lam"):  # NaN fails every comparison: it would switch the term off
            if not 0.0 <= getattr(self, name) < float("inf"):
                raise ValueError(f"PolicyTrainConfig.{name} must be finite and >= 0, got {getattr(self, name)}")
        self.train_config()  # its checks too

    def train_config(self) -> TrainConfig:
        """The optimisation settings :func:`~visuomotor.training.loop.fit` takes."""
        return TrainConfig(
            epochs=self.epochs,
            lr=self.lr,
            seed=self.seed,
            lr_schedule=self.lr_schedule,
            keep=self.keep,
            snapshot_every=self.snapshot_every,
            val_every=self.val_every,
        )

    @property
    def effective_constraint(self) -> str:
        return "none" if self.whole_episodes else self.constraint


@dataclass
class Sequences:
    """Padded sequences: ``x [N, T+1, D]`` rows (inputs are ``[:, :-1]``, targets ``[:, 1:]``)."""

    x: torch.Tensor
    lengths: torch.Tensor
    start: torch.Tensor
    end: torch.Tensor
    names: list[str]
    demo: np.ndarray
    bounds: torch.Tensor | None = None
    bound_state: torch.Tensor | None = None

    def __len__(self) -> int:
        return int(self.x.shape[0])

    def batch(self, idx: np.ndarray) -> dict[str, torch.Tensor]:
        i = torch.from_numpy(idx)
        lengths = self.lengths[i]
        t = int(lengths.max())
        x = self.x[i, : t + 1]
        mask = (torch.arange(t)[None] < lengths[:, None]).float()
        return {
            "x": x[:, :-1],
            "y": x[:, 1:],
            "mask": mask,
            "lengths": lengths,
            "start": self.start[i],
            "end": self.end[i],
            **(
                {"bounds": self.bounds[i], "bound_state": self.bound_state[i]}
                if self.bounds is not None and self.bound_state is not None
                else {}
            ),
        }


def hold_spans(rng: np.random.Generator, shape: tuple[int, int], rate: float, steps: tuple[int, int]) -> np.ndarray:
    """Sample-and-hold indices ``[B, T]``: step t reads the features of step ``idx[b, t] <= t``.

    Each step starts a hold with probability ``rate``; a hold of ``L ~ U{steps}`` steps repeats the
    features the network saw at the step before it. Why (causal confusion, docs/experiments/policy-history.md): with the
    joints closed loop and the features open loop, the block's measured motion during a push tells the
    network the demonstrator's timing, which its own closed-loop joints cannot; trained on that, the
    network *follows* the block instead of moving it, and in closed loop — where the block moves only
    when pushed — it never starts a push. With held features the network has to carry its motion by
    itself for a while, and the features keep telling it where things are.
    """
    b, t = shape
    idx = np.tile(np.arange(t), (b, 1))
    if rate <= 0:
        return idx
    for row in range(b):
        k = 1
        while k < t:
            if rng.random() < rate:
                length = int(rng.integers(steps[0], steps[1] + 1))
                idx[row, k : k + length] = idx[row, k - 1]
                k += length
            else:
                k += 1
    return idx


class SequenceBatches:
    """One epoch's batches; with a seed (training) shuffled, and each unit's start state perturbed by
    ``noise`` (standard deviation per dimension of ``[h, c]``, width ``state_dim``), all from
    ``(seed, epoch)`` so that a resumed run sees the same batches. The first ``feature_dim`` input
    columns are image features: ``feature_hold`` freezes them over random spans (:func:`hold_spans`,
    span lengths ``feature_hold_steps``; the targets stay measured)."""

    def __init__(
        self,
        seqs: Sequences,
        batch_size: int,
        seed: int | None,
        epoch: int,
        noise: float = 0.0,
        state_dim: int = 0,
        joint_noise: float = 0.0,
        joint_dim: int = 0,
        feature_dim: int = 0,
        feature_hold: float = 0.0,
        feature_hold_steps: tuple[int, int] = (5, 20),
    ) -> None:
        self.feature_dim, self.feature_hold, self.feature_hold_steps = feature_dim, feature_hold, feature_hold_steps
        order = np.arange(len(seqs))
        self.noise = None
        self.joint_noise, self.joint_dim, self.seed, self.epoch = joint_noise, joint_dim, seed, epoch
        if seed is not None:
            rng = np.random.default_rng([seed, epoch])
            order = rng.permutation(len(seqs))
            if noise > 0:
                self.noise = torch.from_numpy(rng.normal(0.0, noise, (len(seqs), state_dim)).astype(np.float32))
        self.seqs, self.order, self.bs = seqs, order, batch_size

    def __iter__(self) -> Iterator[dict[str, Any]]:
        return (self[i] for i in range(len(self)))

    def __len__(self) -> int:
        return math.ceil(len(self.order) / self.bs)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        if not 0 <= i < len(self):
            raise IndexError(i)
        idx = self.order[i * self.bs : (i + 1) * self.bs]
        batch = self.seqs.batch(idx)
        if self.noise is not None:
            batch["noise"] = self.noise[torch.from_numpy(idx)]
        if self.seed is not None and self.joint_noise > 0:
            shape = (len(idx), batch["x"].shape[1], self.joint_dim)
            batch["joint_noise"] = self._normal(i, 1, self.joint_noise, shape)
        f = self.feature_dim
        if self.seed is not None and f > 0 and self.feature_hold > 0:
            x = batch["x"]
            rng = np.random.default_rng([self.seed, self.epoch, i, 2])
            held = hold_spans(rng, (x.shape[0], x.shape[1]), self.feature_hold, self.feature_hold_steps)
            feats = torch.gather(x[..., :f], 1, torch.from_numpy(held)[..., None].expand(-1, -1, f))
            batch["x"] = torch.cat([feats, x[..., f:]], dim=-1)
        return batch

    def _normal(self, batch: int, stream: int, std: float, shape: tuple[int, ...]) -> torch.Tensor:
        """Gaussian noise (float32) drawn from ``(seed, epoch, batch, stream)``: a resumed run redraws it."""
        rng = np.random.default_rng([int(self.seed or 0), self.epoch, batch, stream])  # seeded batches only
        return torch.from_numpy(rng.normal(0.0, std, shape).astype(np.float32))


@torch.no_grad()
def demo_features(encoder: ImageEncoder, images: np.ndarray, batch: int = 256) -> torch.Tensor:
    """Normalised features ``[T, Df]`` of a demo's images ``[T, H, W, 3]``."""
    chw = torch.from_numpy(images).permute(0, 3, 1, 2)
    return torch.cat([encoder.encode(chw[i : i + batch]) for i in range(0, len(chw), batch)])


#: The shortest demo train-policy takes: one step and the next, which the LSTM predicts from it.
MIN_DEMO_STEPS = 2
#: How far (rad) a recorded joint may lie past the task's limit: the simulated joints' limits are soft.
LIMIT_TOLERANCE = 0.1


def task_joint_limits(env_id: str) -> tuple[np.ndarray, np.ndarray] | None:
    """The joint limits of the built-in task recorded as ``env_id`` (``None`` for another robot's data)."""
    from visuomotor.envs import DEFAULT_ARM, ENV_ID

    if env_id != ENV_ID:
        return None
    return np.asarray(DEFAULT_ARM.lower), np.asarray(DEFAULT_ARM.upper)


def check_joint_limits(joints: np.ndarray, lower: np.ndarray, upper: np.ndarray, path: str, demo: str) -> None:
    """A :class:`DatasetError` for joints ``[T, J]`` of another count than the task's, or beyond its limits
    by more than :data:`LIMIT_TOLERANCE` (data of another robot, or degrees read as radians)."""
    if joints.shape[1] != len(lower):
        raise DatasetError(path, f"{joints.shape[1]} joints, the task's arm has {len(lower)}", demo)
    beyond = (joints < lower - LIMIT_TOLERANCE) | (joints > upper + LIMIT_TOLERANCE)
    if beyond.any():
        t, j = (int(v) for v in np.argwhere(beyond)[0])
        raise DatasetError(
            path,
            f"joint {j} = {float(joints[t, j]):.3f} rad at step {t} lies outside the task's limits "
            f"[{lower[j]:.2f}, {upper[j]:.2f}]: data of another robot, or another unit (degrees?)",
            demo,
        )


def load_demos(
    path: str, encoder: ImageEncoder, graph: TaskGraph | None = None
) -> tuple[list[dict[str, Any]], TaskGraph]:
    """Per demo: features ``[T, Df]``, joints ``[T, J]`` and unit labels; with ``graph``, the units are
    checked against it and it replaces the file's own."""
    demos = []
    with EpisodeDataset(path) as ds:
        graph = graph or ds.task_graph
        if graph is None:
            raise DatasetError(path, "has no task graph; train-policy needs unit-labelled demos of a compound task")
        if len(ds) == 0:
            raise DatasetError(path, "holds no demos; record some with `visuomotor collect`")
        limits = task_joint_limits(ds.env_id)
        for i in range(len(ds)):
            ep = ds.load(i)
            if not ep.units:
                raise DatasetError(path, "has no unit labels; add them with `visuomotor label`", ds.keys[i])
            if ep.num_samples < MIN_DEMO_STEPS:
                raise DatasetError(
                    path,
                    f"{ep.num_samples} step(s): train-policy needs demos of at least {MIN_DEMO_STEPS} (a step and "
                    "the next one the LSTM learns to predict)",
                    ds.keys[i],
                )
            if limits is not None:
                check_joint_limits(ep.joints, *limits, path, ds.keys[i])
            try:
                check_units(ep.units, ep.num_samples, "units", graph)
            except ValueError as exc:
                raise DatasetError(path, f"{exc} (--task-graph)", ds.keys[i]) from exc
            demo = {
                "features": demo_features(encoder, ep.images),
                "joints": torch.from_numpy(ep.joints),
                "units": ep.units,
                "actions": ep.actions,
                "index": i,
            }
            demos.append(demo)
        return demos, graph


def drop_holds(demo: dict[str, Any]) -> dict[str, Any]:
    """Remove the steps where the demonstrator holds still (a repeated command) and re-index its units.

    The expert ends every unit with 2-4 steps of holding the attractor posture. Kept in training, those
    steps teach "near the attractor with the arm at rest, stay", and closed loop the network's state
    settles into the attractor as a fixed point and the next unit never starts. Without them every
    training step moves, and a unit flows straight into the next.
    """
    from visuomotor.envs.task_graph import UnitSegment

    actions = demo["actions"]
    keep = np.ones(len(actions), dtype=bool)
    keep[1:] = ~np.all(actions[1:] == actions[:-1], axis=1)
    new_index = np.concatenate([[0], np.cumsum(keep)])  # row t -> count of kept rows before t

    def remap(t: int) -> int:
        return int(new_index[min(t, len(keep))])

    units = [UnitSegment(u.name, u.from_state, u.to_state, remap(u.t_start), remap(u.t_end)) for u in demo["units"]]
    rows = torch.from_numpy(np.nonzero(keep)[0])
    return {
        **demo,
        "features": demo["features"][rows],
        "joints": demo["joints"][rows],
        "actions": actions[keep],
        "units": units,
    }


def rest_at_end(
    demo: dict[str, Any], final: dict[str, Any], steps: int, posture: torch.Tensor | None = None
) -> dict[str, Any]:
    """Append ``steps`` copies of ``final``'s last row (features, joints; the recorded demo's final
    observation, the arm at rest) to ``demo`` and extend its last unit over them. With ``posture
    [J]`` the appended rows hold the joints (and commands) there instead; the features stay the final
    row's."""
    if steps == 0:
        return demo
    rows = {key: final[key][-1:] for key in ("features", "joints")}
    rest_action = final["actions"][-1:]
    if posture is not None:
        rows["joints"] = posture[None].to(demo["joints"].dtype)
        if demo["actions"].shape[1] == posture.shape[0]:  # joint targets: the posture is the command
            rest_action = posture[None].numpy().astype(demo["actions"].dtype)
    out = dict(demo)
    for key, row in rows.items():
        out[key] = torch.cat([demo[key], row.expand(steps, -1)])
    *head, last = demo["units"]
    out["units"] = [*head, replace(last, t_end=last.t_end + steps)]
    out["actions"] = np.concatenate([demo["actions"], np.repeat(rest_action, steps, axis=0)])
    return out


def start_posture(demos: list[dict[str, Any]], start_state: str) -> torch.Tensor:
    """The median first-row joints ``[J]`` of the demos whose first unit leaves ``start_state``."""
    rows = [d["joints"][0] for d in demos if d["units"] and d["units"][0].from_state == start_state]
    if not rows:
        raise ValueError(f"no demo starts in {start_state!r}; rest_posture='start' needs some that do")
    return torch.stack(rows).median(0).values


def build_sequences(demos: list[dict[str, Any]], model: AttractorLSTM, whole: bool, chain: bool = False) -> Sequences:
    """Unit sequences (default), whole demos (``whole``), or chained units (``chain``: the whole demo, the
    state carried across units and the constraint applied at each boundary)."""
    rows, lengths, start, end, names, demo_ids = [], [], [], [], [], []
    bounds: list[list[tuple[int, int]]] = []
    for d in demos:
        x = torch.cat([d["features"], model.normalise_joints(d["joints"])], dim=1)
        n = len(x)
        units = d["units"]
        windows = [units] if chain or whole else [[u] for u in units]
        for w in windows:
            a, b = w[0].t_start, min(w[-1].t_end, n - 1)
            if b - a < 1:
                continue
            name = w[0].name if len(w) == 1 and not whole else "episode" if len(w) == len(units) else "chain"
            rows.append(x[a : b + 1])
            lengths.append(b - a)
            start.append(model.state_index(w[0].from_state))
            end.append(model.state_index(w[-1].to_state))
            names.append(name)
            demo_ids.append(d["index"])
            if chain:
                # The state after input row t_end - 1 is H at the unit's end (row t_end, its arrival posture).
                bounds.append([(min(u.t_end, n - 1) - 1 - a, model.state_index(u.to_state)) for u in w])
    t = max(lengths)
    x = _pad(rows, t + 1)
    seqs = Sequences(x, torch.tensor(lengths), torch.tensor(start), torch.tensor(end), names, np.array(demo_ids))
    if chain:
        k = max(len(b) for b in bounds)
        seqs.bounds = torch.full((len(bounds), k), -1, dtype=torch.long)
        seqs.bound_state = torch.zeros((len(bounds), k), dtype=torch.long)
        for i, bl in enumerate(bounds):
            for j, (step, state) in enumerate(bl):
                seqs.bounds[i, j], seqs.bound_state[i, j] = step, state
    return seqs


def _pad(rows: list[torch.Tensor], length: int) -> torch.Tensor:
    """Rows ``[T_i, D]`` zero-padded into one ``[N, length, D]`` tensor."""
    out = torch.zeros(len(rows), length, rows[0].shape[1])
    for i, r in enumerate(rows):
        out[i, : len(r)] = r
    return out


@torch.no_grad()
def calibrate_decoding(model: AttractorLSTM, seqs: Sequences) -> dict[str, Any]:
    """Distances for online attractor decoding: how far unit ends lie from their attractor.

    ``threshold`` = 2 x the 95th percentile of those distances, capped at half the smallest distance
    between two attractors, so a state is decoded only when it is clearly near one attractor.
    """
    model.eval()
    idx = np.arange(len(seqs))
    b = seqs.batch(idx)
    _, states, final = model.rollout(b["x"], b["start"], b["lengths"])
    att = model.attractors()
    if seqs.bounds is not None:
        at, state = boundary_states(states, b["bounds"], b["bound_state"])
        d_end = (at - att[state]).norm(dim=1).numpy()
    else:
        d_end = (final - att[b["end"]]).norm(dim=1).numpy()
    pair = torch.cdist(att, att).numpy()
    off = pair[~np.eye(len(pair), dtype=bool)]
    cap = 0.5 * float(off.min()) if off.size else float("inf")
    threshold = min(2.0 * float(np.percentile(d_end, 95)), cap)
    return {
        "threshold": threshold,
        "end_distance_p95": float(np.percentile(d_end, 95)),
        "end_distance_mean": float(d_end.mean()),
        "attractor_distance_min": float(off.min()) if off.size else None,
    }


def train_policy(config: PolicyTrainConfig, resume: bool = False, progress: bool = True) -> dict[str, Any]:
    """Train the LSTM and write the policy folder (holding its encoder as ``encoder/``).

    The training runs on one PyTorch thread: a step of this small recurrent model is a sequence of tiny
    kernels, so a second thread only slows it, and the result then does not depend on
    the machine's core count. The image features are computed before, on the caller's threads (the
    encoder's inference gives the same bits on one thread or two, tested).
    """
    torch.set_flush_denormal(True)
    out = Path(config.out)
    encoder = load_encoder(config.encoder)
    data_sha256 = file_sha256(config.data)  # the fingerprint of what is read next (resume checks it)
    override = TaskGraph.from_file(config.task_graph) if config.task_graph else None
    demos, graph = load_demos(config.data, encoder, override)
    train_ids, val_ids = split_demos(len(demos), config.val_share, config.seed)
    posture = start_posture(demos, graph.start_state) if config.rest_posture == "start" else None
    demos = [rest_at_end(drop_holds(d) if config.drop_holds else d, d, config.rest_steps, posture) for d in demos]
    torch.manual_seed(config.seed)
    mcfg = AttractorLSTMConfig(
        feature_dim=encoder.feature_dim,
        joint_dim=int(demos[0]["joints"].shape[1]),
        states=graph.states,
        hidden=config.hidden,
        constraint=config.effective_constraint,
        lam=config.lam,
        input_noise=config.input_noise,
    )
    model = AttractorLSTM(mcfg)
    joints = torch.cat([demos[i]["joints"] for i in train_ids])
    model.joint_min.copy_(joints.min(0).values)
    model.joint_max.copy_(joints.max(0).values)
    seq_args = (model, config.whole_episodes, config.chain and not config.whole_episodes)
    train = build_sequences([demos[i] for i in train_ids], *seq_args)
    val = build_sequences([demos[i] for i in val_ids], *seq_args) if val_ids else train
    t0 = time.perf_counter()
    with one_torch_thread():
        result = _fit_policy(model, mcfg, config, train, val, out, resume, progress, data_sha256)
        seconds = time.perf_counter() - t0
        decoding = calibrate_decoding(model, train)
    # The encoder goes in with the policy, as one change (the old policy and its encoder/ stay until then).
    encoder_files = {
        f"encoder/{name}": (Path(config.encoder) / name).read_bytes()
        for name in ENCODER_FILES
        if (Path(config.encoder) / name).is_file()
    }
    extra = {
        "train": asdict(config),
        # Fingerprints: run refuses an encoder/ replaced after training; the data's, for the record.
        "encoder_sha256": hashlib.sha256(encoder_files["encoder/model.safetensors"]).hexdigest(),
        "encoder_config_sha256": hashlib.sha256(encoder_files["encoder/config.json"]).hexdigest(),
        "data_sha256": data_sha256,
        "task_graph": graph.to_dict(),
        "decoding": decoding,
        "data": {
            "path": config.data,
            "train_demos": train_ids,
            "val_demos": val_ids,
            "train_sequences": len(train),
            "val_sequences": len(val),
        },
        "best_epoch": result["best_epoch"],
        "best_val_loss": result["best_val"],
        "train_seconds": seconds,
    }
    save_checkpoint(out, "policy", "attractor_lstm", asdict(mcfg), model.state_dict(), extra, encoder_files)
    _loss_plot(out, result["history"])
    return {
        "out": str(out),
        "seconds": seconds,
        "best_epoch": result["best_epoch"],
        "best_val_loss": result["best_val"],
        "validated": bool(val_ids),
        "decoding": decoding,
    }


def _fit_policy(
    model: AttractorLSTM,
    mcfg: AttractorLSTMConfig,
    config: PolicyTrainConfig,
    train: Sequences,
    val: Sequences,
    out: Path,
    resume: bool,
    progress: bool,
    data_sha256: str,
) -> dict[str, Any]:
    """:func:`~visuomotor.training.loop.fit` over the sequences' batches (the seeded training batches with
    their noise and feature holds, the validation batches as they are)."""
    return fit(
        model,
        lambda e: SequenceBatches(
            train,
            config.batch_size,
            config.seed,
            e,
            mcfg.start_noise,
            2 * mcfg.hidden,
            mcfg.input_noise,
            mcfg.joint_dim,
            mcfg.feature_dim,
            config.feature_hold,
            config.feature_hold_steps,
        ),
        lambda: SequenceBatches(val, config.batch_size, None, 0),
        config.train_config(),
        out,
        resume=resume,
        overwrite=config.overwrite,
        progress=progress,
        desc=f"train-policy {config.effective_constraint}",
        run_config={**asdict(config), "data_sha256": data_sha256},  # resume: the same data
    )


def _loss_plot(out: Path, history: list[dict[str, Any]]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.2))
    for key in ("train/loss", "val/loss", "train/predict", "train/constraint"):
        rows = [h for h in history if key in h]  # the validation loss: the epochs it was measured
        if rows:
            ax.plot([h["epoch"] for h in rows], [h[key] for h in rows], label=key)
    ax.set_yscale("log")
    ax.set_xlabel("epoch")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "loss_curves.png", dpi=100)
    plt.close(fig)
