"""The typed settings of ``visuomotor rl`` (docs/methods.md B2): the run, its cost weights and the GPS policy.

:class:`RLConfig` holds them all (the learner's own, :class:`~visuomotor.rl.learner.LearnerConfig`,
nested); ``rl --GROUP.FIELD VALUE`` reaches every field.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any, Literal

from visuomotor.rl.costs import RAMPS, Ramp
from visuomotor.rl.learner import LearnerConfig
from visuomotor.rl.tasks import STATES, State


@dataclass
class PolicyConfig:
    """The global policy and its S-step (defaults: a state policy of the size the GPS code uses)."""

    #: Hidden units per layer and hidden layers of the policy network.
    hidden: int = 64
    layers: int = 2
    #: Adam steps per S-step, minibatches of ``batch`` (state, target) pairs drawn from all conditions.
    steps: int = 400
    #: Adam steps of the first S-step, from the random network to the controllers the stage starts from.
    first_steps: int = 2000
    #: (state, target) pairs per minibatch; Adam's learning rate.
    batch: int = 128
    lr: float = 1e-3
    #: The time ``t / T`` as an extra input (design choice, module docstring).
    time_input: bool = True
    #: Whose rollouts the iterations after the first sample: ``"policy"`` (on-policy MDGPS) or
    #: ``"controllers"`` (off-policy: each condition's linear-Gaussian controller, which the KL bound
    #: keeps near the policy).
    sampling: Literal["policy", "controllers"] = "policy"

    def __post_init__(self) -> None:
        if min(self.hidden, self.layers, self.steps, self.first_steps, self.batch) < 1 or not self.lr > 0:
            raise ValueError(f"PolicyConfig: hidden, layers, steps, batch and lr must be positive, got {self}")
        if self.sampling not in ("policy", "controllers"):
            raise ValueError(f"PolicyConfig.sampling must be 'policy' or 'controllers', got {self.sampling!r}")


def _check_choices(config: Any, **choices: tuple[str, ...]) -> None:
    """Raise ``ValueError`` naming the field when one of ``config``'s string fields is not among its choices."""
    for name, allowed in choices.items():
        value = getattr(config, name)
        if value not in allowed:
            raise ValueError(f"{type(config).__name__}.{name} must be one of {list(allowed)}, got {value!r}")


@dataclass
class CostWeights:
    """Weights of the cost terms (``0.5 l2 d^2 + 0.5 l1 log(alpha + d^2)`` each, distances in metres;
    feature points in the encoder's [-1, 1] units)."""

    #: Oracle: fingertip to object, object to goal; vision/blind: fingertip to the push end, feature
    #: points to the goal image's (their [-1, 1] units); the torque term on the actions.
    tip_object: float = 1.0
    object_goal: float = 10.0
    tip_target: float = 1.0
    features: float = 1.0
    torque: float = 1e-2
    #: The squared and log terms' weights and the log term's offset (``alpha``).
    l2: float = 1.0
    l1: float = 1.0
    alpha: float = 1e-4
    #: The last step's weight relative to the others.
    final_weight: float = 5.0
    #: Time profile of the vision and blind costs' target terms (tip to the push end, feature points to
    #: the goal image's): ``constant``, ``quadratic`` or ``final`` (:func:`costs.time_weights`).
    target_ramp: Ramp = "constant"

    def __post_init__(self) -> None:
        _check_choices(self, target_ramp=RAMPS)


@dataclass
class RLConfig:
    """Everything ``rl`` needs (docs/methods.md B2); the environment's preset (``configs/rl/<env>.json``) sets
    what differs for it."""

    #: The Gymnasium task.
    env: Literal["Pusher-v5", "Reacher-v5", "fetch-push"] = "Pusher-v5"
    #: The controllers' state: the simulator's object positions (``oracle``), the spatial encoder's
    #: feature points (``vision``, the four-stage pipeline) or the robot's own joints only (``blind``).
    state: State = "oracle"
    #: The run folder.
    out: str = "runs/rl"
    #: Learner iterations (stage 4 for vision; stage 1 takes --stage1-iterations).
    iterations: int = 10
    #: Rollouts per condition and iteration.
    samples: int = 5
    #: Training conditions (object or target positions) with a controller each.
    initial_conditions: int = 4
    seed: int = 0
    #: Noise-free rollouts per condition that measure the final distance.
    test_rollouts: int = 10
    #: Every rollout moves the object (Reacher: the target) uniformly within this many metres.
    perturbation: float = 0.02
    #: The initial controller: a PD law along a scripted joint path (Pusher: behind the object, then through
    #: it), gains ``kp`` on the joint error and ``kd`` on the joint velocity, action variance ``init_variance``.
    init_variance: float = 0.1
    kp: float = 2.0
    kd: float = 0.5
    learner: LearnerConfig = field(default_factory=LearnerConfig)
    costs: CostWeights = field(default_factory=CostWeights)
    #: Guided policy search (``rl --gps``, :mod:`visuomotor.rl.gps`; docs/methods.md B2 step 5): after the
    #: learner's controllers (for ``vision``, stage 4's) a last stage of ``gps_iterations`` trains one
    #: neural-network policy over the conditions from them.
    gps: bool = False
    #: Iterations of the GPS stage.
    gps_iterations: int = 10
    #: The GPS stage's first KL step multiplier per condition: ``"reset"`` (1: its bound is to the
    #: linearised policy, another reference than the learner's) or ``"inherit"`` (the learner's last).
    gps_step: Literal["reset", "inherit"] = "reset"
    #: What the GPS stage starts from besides the controllers: ``"none"``, or ``"previous"``, the previous
    #: stage's last rollouts per condition (``samples.safetensors``: its dynamics priors' trajectories) for
    #: its own priors and its first S-step (more states to imitate on, no extra trial; docs/gps.md).
    gps_samples: Literal["none", "previous"] = "previous"
    #: The GPS policy.
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    #: Which controller a stage returns per condition: ``"last"`` (the final update, never sampled) or
    #: ``"best"`` (of the controllers the stage sampled, the one whose rollouts had the lowest mean
    #: cost; the learner's own measurement, like a best checkpoint by validation loss).
    keep: Literal["last", "best"] = "last"
    #: Stage 4's dynamics prior before its first iteration: ``"none"`` (its own samples only) or
    #: ``"images"``, seeded with the stage-2 image rollouts replayed as vision states
    #: (:func:`pipeline.stage2_trajectories`; no extra trial).
    vision_prior: Literal["none", "images"] = "none"
    #: Stage 4's KL step multiplier per condition at its first iteration: ``"reset"`` (1, as a new
    #: learner) or ``"inherit"``, the multiplier stage 1 ended with on that condition (its start is stage
    #: 1's controller re-expressed, so the step that the predictions on it earned carries over; the
    #: multiplier still adapts from there within ``[min_step_mult, max_step_mult]``).
    vision_step: Literal["reset", "inherit"] = "reset"
    #: Rollouts per condition and iteration of the vision pipeline's stage 4 (0: ``samples``, as stage 1).
    #: More samples per update steady the step adaptation and the kept controller's choice, both measured
    #: on the samples' mean cost under the 2 cm perturbation.
    vision_samples: int = 0
    #: Stage 3 (spatial encoder only): train this many encoders from different seeds for
    #: ``encoder_candidate_epochs`` each, continue the one whose most present moving kept point scores
    #: highest (`encoders.train.candidate_score`, no object position used) to the full epochs. 1: one
    #: encoder, from the run's seed. Candidate ``k`` has seed ``seed + 1000 k`` (candidate 0 is the
    #: single encoder's own run, so where it is chosen the encoder is the same as with 1).
    encoder_candidates: int = 1
    #: Epochs of each candidate encoder before the choice.
    encoder_candidate_epochs: int = 3

    def __post_init__(self) -> None:
        if self.state not in STATES:
            raise ValueError(f"RLConfig.state must be one of {list(STATES)}, got {self.state!r}")
        _check_choices(
            self,
            keep=("last", "best"),
            vision_prior=("none", "images"),
            vision_step=("reset", "inherit"),
            gps_step=("reset", "inherit"),
            gps_samples=("none", "previous"),
        )
        if min(self.iterations, self.initial_conditions, self.test_rollouts, self.gps_iterations) < 1:
            raise ValueError("RLConfig: iterations, gps_iterations, initial_conditions and test_rollouts must be >= 1")
        if self.seed < 0:
            raise ValueError(f"RLConfig.seed must be >= 0, got {self.seed}")
        if self.samples < 2:
            raise ValueError(f"RLConfig.samples must be >= 2 (a dynamics fit needs spread), got {self.samples}")
        if self.encoder_candidates < 1 or self.encoder_candidate_epochs < 1:
            raise ValueError(
                "RLConfig: encoder_candidates and encoder_candidate_epochs must be >= 1, got "
                f"{self.encoder_candidates} and {self.encoder_candidate_epochs}"
            )
        if self.vision_samples == 1 or self.vision_samples < 0:
            raise ValueError(f"RLConfig.vision_samples must be 0 (as samples) or >= 2, got {self.vision_samples}")
        if isinstance(self.learner, dict):
            self.learner = LearnerConfig(**self.learner)
        if isinstance(self.costs, dict):
            self.costs = CostWeights(**self.costs)
        if isinstance(self.policy, dict):
            self.policy = PolicyConfig(**self.policy)
        LearnerConfig(**asdict(self.learner))


def config_for_env(env: str, **overrides: Any) -> RLConfig:
    """An :class:`RLConfig` with the environment's preset (``configs/rl/<env>.json``), then ``overrides``
    (``None`` values skipped)."""
    from visuomotor.configs import load_preset, preset_names

    preset = load_preset("rl", env) if env in preset_names("rl") else {}
    kw = {**preset, **{k: v for k, v in overrides.items() if v is not None}}
    return RLConfig(**{**kw, "env": env})
