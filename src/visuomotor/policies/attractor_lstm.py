"""The multiple-attractor predictive LSTM (Kase et al. 2019, sec. III-C/D; docs/methods.md A3-A4).

Notation (paper -> code): ``x_t = [f_t, j_t]`` -> ``x [B, T, D]`` (image features then joints, both
normalised to [-1, 1]); ``H_q(0)`` -> :meth:`initial_state` (learnable, one per attractor state);
``H_p(T_p)`` -> the hidden and cell state after the last step of unit sequence p.

- Prediction (A3): the LSTM maps ``x_t`` to ``x_{t+1}``. In training the joint part of the input is the
  model's own previous prediction after the first step (closed loop) and the image part is measured
  (open loop), through a per-modality blend ``input = a * measured + (1 - a) * predicted``
  (``blend_joints = 0``, ``blend_features = 1``).
- Constraint (A4): ``L = L_predict + lambda * L_constraint`` with
  ``L_constraint = sum_{(p, q) in E} ||H_p(T_p) - H_q(0)||^2``. With initial states per start state,
  ``H_q(0) = H0[from(q)] = H0[to(p)]`` for every q that may follow p, so the sum reduces to pulling each
  unit's final state to the initial state of the state it ends in (each pair of E counted once per unit
  sequence). **(design choice)** ``H`` = hidden and cell state; initial states per *state*, not per unit.

Baselines by the same code: ``constraint="single"`` (one shared initial state that every unit starts
from and is pulled back to: the authors' earlier single-attractor method), ``constraint="none"``
(per-state initial states, no constraint term).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal, cast, get_args

import torch
from torch import nn

Constraint = Literal["multi", "single", "none"]
CONSTRAINTS: tuple[str, ...] = get_args(Constraint)


@dataclass
class AttractorLSTMConfig:
    feature_dim: int
    joint_dim: int
    states: tuple[str, ...] = ("HOME", "AT_BLOCK", "READY")
    hidden: int = 64
    constraint: str = "multi"
    #: The constraint's weight: 0.1 with the rows of rest at HOME; with 1.0 the hidden state reached the
    #: HOME attractor before the arm reached HOME (docs/experiments/policy-history.md).
    lam: float = 0.1
    blend_joints: float = 0.0
    blend_features: float = 1.0
    init_scale: float = 0.5
    residual: bool = True
    start_noise: float = 0.03
    #: Training only: Gaussian noise (std, normalised units) added to the joint part of every input step,
    #: so the network learns to steer back from states near, but off, the demonstrations. The batches
    #: carry the noise (``joint_noise``), drawn from the run's seed, so a resumed run sees the same.
    input_noise: float = 0.0
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.states = tuple(self.states)
        if self.constraint not in CONSTRAINTS:
            raise ValueError(
                f"AttractorLSTMConfig.constraint must be one of {list(CONSTRAINTS)}, got {self.constraint!r}"
            )
        if self.lam < 0:
            raise ValueError(f"AttractorLSTMConfig.lam (lambda) must be >= 0, got {self.lam}")
        for name in ("blend_joints", "blend_features"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"AttractorLSTMConfig.{name} must lie in [0, 1], got {getattr(self, name)}")
        if self.hidden < 1 or self.feature_dim < 0 or self.joint_dim < 1:
            raise ValueError("AttractorLSTMConfig: hidden and joint_dim must be >= 1, feature_dim >= 0")

    @property
    def input_dim(self) -> int:
        return self.feature_dim + self.joint_dim

    @property
    def n_initial(self) -> int:
        return 1 if self.constraint == "single" else len(self.states)


def boundary_states(
    states: torch.Tensor, bounds: torch.Tensor, bound_state: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """States at unit boundaries of chained sequences: ``states [B, T, 2H]``, ``bounds [B, K]`` step
    indices (-1 = padding), ``bound_state [B, K]`` attractor indices -> ``[M, 2H]`` and ``[M]``."""
    valid = bounds >= 0
    rows = torch.arange(len(valid))[:, None].expand_as(valid)[valid]
    return states[rows, bounds[valid]], bound_state[valid]


def last_steps(seq: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
    """Each padded sequence's row at its last valid step: ``seq [B, T, ...]``, ``lengths [B]`` ->
    ``[B, ...]`` (row 0 for an empty sequence)."""
    return seq[torch.arange(len(seq)), (lengths - 1).clamp_min(0)]


class ClosedLoopUnroll(torch.autograd.Function):
    """The LSTM over its own joint predictions, with the backward pass written out (BPTT by hand).

    Per step ``k`` (the equations of :class:`torch.nn.LSTMCell`, gates ``i, f, g, o``; docs/methods.md A3):

    ``j_k = a m_k + (1 - a) jhat_{k-1} + n_k`` (``j_0 = m_0``: measured joints ``m``, blend ``a``, noise
    ``n``), ``z_k = G_k + j_k W_j + h_{k-1} W_hh``, ``c_k = sig(z_f) c_{k-1} + sig(z_i) tanh(z_g)``,
    ``h_k = sig(z_o) tanh(c_k)``, ``jhat_k = j_k + h_k W_hj + b_hj`` (without ``residual``: no ``j_k``).

    ``G [B, T, 4H]`` is everything in the gates that does not depend on the loop (the image features'
    share and the biases). Returns ``h [B, T, H]``, ``c [B, T, H]`` and ``jhat [B, T, J]``.

    Why by hand: the loop's tensors are tiny (``[B, 4H]``), so recorded by autograd each step costs
    ~25 graph nodes of kernel-launch overhead, forward and backward. Here the forward runs without a
    graph, keeps what the backward needs for all steps at once (the gate derivatives are computed after
    the loop over the stacked gates), and the backward loop carries only ``dL/dh``, ``dL/dc`` and
    ``dL/dj`` back through time; the weight gradients are three matrix products over all steps. The
    gradients equal autograd's up to float rounding (``tests/test_policy.py``, ``gradcheck`` in float64).
    """

    @staticmethod
    def forward(
        ctx: Any,
        gates: torch.Tensor,
        measured: torch.Tensor,
        noise: torch.Tensor | None,
        h0: torch.Tensor,
        c0: torch.Tensor,
        w_j: torch.Tensor,
        w_hh: torch.Tensor,
        w_hj: torch.Tensor,
        b_hj: torch.Tensor,
        blend: float,
        residual: bool,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        t, n = gates.shape[1], h0.shape[1]
        h, c, j = h0, c0, measured[:, 0]
        gate_steps = gates.unbind(1)
        hs, cs, js, inputs, sigs, cands = [], [], [], [], [], []
        for k in range(t):
            if k > 0:
                if blend:
                    j = blend * measured[:, k] + (1.0 - blend) * j
                if noise is not None:
                    j = j + noise[:, k]
            inputs.append(j)
            z = torch.addmm(torch.addmm(gate_steps[k], j, w_j), h, w_hh)
            s = z.sigmoid()  # i, f and o (the g block's sigmoid is unused)
            g = z[:, 2 * n : 3 * n].tanh()
            c = torch.addcmul(s[:, n : 2 * n] * c, s[:, :n], g)
            h = s[:, 3 * n :] * c.tanh()
            out = torch.addmm(b_hj, h, w_hj)
            j = j + out if residual else out
            hs.append(h)
            cs.append(c)
            js.append(j)
            sigs.append(s)
            cands.append(g)
        hh, cc, jj = torch.stack(hs, 1), torch.stack(cs, 1), torch.stack(js, 1)
        saved = (hh, cc, torch.stack(sigs, 1), torch.stack(cands, 1), torch.stack(inputs, 1), h0, c0)
        ctx.save_for_backward(*saved, w_j, w_hh, w_hj)
        ctx.blend, ctx.residual = blend, residual
        return hh, cc, jj

    @staticmethod
    def backward(
        ctx: Any, d_h: torch.Tensor, d_c: torch.Tensor, d_jhat: torch.Tensor
    ) -> tuple[torch.Tensor | None, ...]:
        hh, cc, sig, g, inputs, h0, c0, w_j, w_hh, w_hj = ctx.saved_tensors
        blend, residual = ctx.blend, ctx.residual
        b, t, n = hh.shape
        i, f, o = sig[..., :n], sig[..., n : 2 * n], sig[..., 3 * n :]
        c_prev = torch.cat([c0[:, None], cc[:, :-1]], 1)
        h_prev = torch.cat([h0[:, None], hh[:, :-1]], 1)
        tc = cc.tanh()
        # dL/dz = [dc g i', dc c_prev f', dc i (1 - g^2), dh tanh(c) o'] with s' = s (1 - s).
        gate_factor = torch.cat([g * i * (1 - i), c_prev * f * (1 - f), i * (1 - g * g), tc * o * (1 - o)], -1)
        cell_factor = o * (1 - tc * tc)  # dh_k -> dc_k
        w_hj_t, w_hh_t, w_j_t = w_hj.T, w_hh.T, w_j.T
        d_h_next, d_c_next = torch.zeros_like(h0), torch.zeros_like(c0)
        d_j_next = torch.zeros_like(inputs[:, 0])  # dL/dj_{k+1}, the next step's joint input
        steps = zip(
            d_h.unbind(1),
            d_c.unbind(1),
            d_jhat.unbind(1),
            gate_factor.unbind(1),
            cell_factor.unbind(1),
            f.unbind(1),
            strict=True,
        )
        d_zs, d_outs = [], []
        for dh_k, dc_k, djhat_k, gf_k, cf_k, f_k in reversed(list(steps)):
            d_out = djhat_k + (d_j_next if blend == 0 else (1.0 - blend) * d_j_next)
            dh = torch.addmm(dh_k + d_h_next, d_out, w_hj_t)
            dc = torch.addcmul(dc_k + d_c_next, dh, cf_k)
            d_z = torch.cat([dc, dc, dc, dh], 1) * gf_k
            d_c_next = dc * f_k
            d_h_next = d_z @ w_hh_t
            d_j_next = torch.addmm(d_out, d_z, w_j_t) if residual else d_z @ w_j_t
            d_zs.append(d_z)
            d_outs.append(d_out)
        d_gates = torch.stack(d_zs[::-1], 1)
        d_out_all = torch.stack(d_outs[::-1], 1)
        flat_z = d_gates.reshape(-1, 4 * n)
        d_w_j = inputs.reshape(b * t, -1).T @ flat_z
        d_w_hh = h_prev.reshape(b * t, n).T @ flat_z
        d_w_hj = hh.reshape(b * t, n).T @ d_out_all.reshape(b * t, -1)
        d_b_hj = d_out_all.sum((0, 1))
        return d_gates, None, None, d_h_next, d_c_next, d_w_j, d_w_hh, d_w_hj, d_b_hj, None, None


class AttractorLSTM(nn.Module):
    """``x_t [B, D] -> x_{t+1} [B, D]`` with learnable initial states ``H0 [S, 2, hidden]``."""

    blend: torch.Tensor
    joint_min: torch.Tensor
    joint_max: torch.Tensor

    def __init__(self, config: AttractorLSTMConfig) -> None:
        super().__init__()
        self.config = config
        d, h = config.input_dim, config.hidden
        self.cell = nn.LSTMCell(d, h)
        self.head = nn.Linear(h, d)
        # Distinct random starts, so the attractors do not begin on top of each other.
        self.h0 = nn.Parameter(config.init_scale * torch.randn(config.n_initial, h).tanh())
        self.c0 = nn.Parameter(config.init_scale * torch.randn(config.n_initial, h))
        blend = torch.cat(
            [
                torch.full((config.feature_dim,), config.blend_features),
                torch.full((config.joint_dim,), config.blend_joints),
            ]
        )
        self.register_buffer("blend", blend)
        # Joint normalisation to [-1, 1] (features arrive normalised by their encoder).
        self.register_buffer("joint_min", -torch.ones(config.joint_dim))
        self.register_buffer("joint_max", torch.ones(config.joint_dim))

    # ------------------------------------------------------------------ normalisation
    def normalise_joints(self, j: torch.Tensor) -> torch.Tensor:
        lo, span = self._joint_span()
        return 2.0 * (j - lo) / span - 1.0

    def _joint_span(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``joint_min`` and ``(joint_max - joint_min).clamp_min(1e-6)``, the latter recomputed only when
        a bound changes (it is in the control loop; the same bits as computing it every call)."""
        buffers = cast(dict[str, torch.Tensor], self._buffers)  # not the modules' __getattr__: the control loop
        lo, hi = buffers["joint_min"], buffers["joint_max"]
        key = (lo._version, hi._version, lo.data_ptr(), hi.data_ptr())
        cached = self.__dict__.get("_span_cache")
        if cached is None or cached[0] != key:
            cached = self.__dict__["_span_cache"] = (key, (hi - lo).clamp_min(1e-6))
        return lo, cached[1]

    def denormalise_joints(self, jn: torch.Tensor) -> torch.Tensor:
        return (jn + 1.0) / 2.0 * (self.joint_max - self.joint_min) + self.joint_min

    # ------------------------------------------------------------------ states
    def state_index(self, state: str) -> int:
        """Index of a state's initial hidden state (always 0 for the single-attractor model)."""
        return 0 if self.config.constraint == "single" else self.config.states.index(state)

    def initial_state(self, index: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``H_q(0)`` for each row: ``index [B]`` -> ``(h, c)`` each ``[B, hidden]``."""
        return self.h0[index], self.c0[index]

    def attractors(self) -> torch.Tensor:
        """The learned initial states as points ``[S, 2 * hidden]`` (h then c)."""
        return torch.cat([self.h0, self.c0], dim=1)

    # ------------------------------------------------------------------ dynamics
    def step(
        self, x: torch.Tensor, hc: tuple[torch.Tensor, torch.Tensor]
    ) -> tuple[torch.Tensor, tuple[torch.Tensor, torch.Tensor]]:
        """One LSTM step: ``x [B, D]`` -> prediction of the next step ``[B, D]`` and the new ``(h, c)``.

        With ``residual`` (default) the output layer gives the change, ``x_{t+1} = x_t + head(h_t)``: the
        prediction is still the absolute next step, but a network that is off by a constant no longer
        commands a constant offset from where the arm is (**design choice**, docs/policy.md).
        """
        if x.dim() != 2:
            raise ValueError(f"AttractorLSTM.step takes x [B, D], got {list(x.shape)}")
        # nn.LSTMCell's and nn.Linear's own kernels, called without the modules' per-call overhead (a
        # third of a step's time at batch 1; the same bits).
        p, q = self.cell._parameters, self.head._parameters
        h, c = torch.lstm_cell(x, hc, p["weight_ih"], p["weight_hh"], p["bias_ih"], p["bias_hh"])  # type: ignore[arg-type]
        out = nn.functional.linear(h, q["weight"], q["bias"])  # type: ignore[arg-type]
        return (x + out if self.config.residual else out), (h, c)

    def rollout(
        self,
        x: torch.Tensor,
        start: torch.Tensor,
        lengths: torch.Tensor,
        noise: torch.Tensor | None = None,
        joint_noise: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Unroll over padded sequences with the per-modality blend (docs/methods.md A3).

        ``x [B, T, D]`` measured inputs, ``start [B]`` initial-state indices, ``lengths [B]`` valid steps.
        Returns predictions ``[B, T, D]``, hidden+cell states ``[B, T, 2H]`` and the final state of each
        sequence (after its last valid step) ``[B, 2H]``. ``noise [B, 2H]`` is added to the initial states,
        ``joint_noise [B, T, J]`` to the joint inputs.

        With the image features fully open loop (``blend_features = 1``, the default) the unroll takes
        :meth:`_rollout_open_features`, the same equations with the feature half of the work done for all
        steps at once; otherwise :meth:`_rollout_blend`, the step-by-step form.
        """
        h0, c0 = self.initial_state(start)
        if noise is not None:
            h = self.config.hidden
            h0, c0 = h0 + noise[:, :h], c0 + noise[:, h:]
        unroll = self._rollout_open_features if self.config.blend_features == 1.0 else self._rollout_blend
        p, s = unroll(x, (h0, c0), joint_noise)
        return p, s, last_steps(s, lengths)

    def _rollout_blend(
        self, x: torch.Tensor, hc: tuple[torch.Tensor, torch.Tensor], joint_noise: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`rollout`'s predictions and states step by step through :meth:`step`, for any blend."""
        preds, states = [], []
        pred = x[:, 0]
        for k in range(x.shape[1]):
            inp = x[:, 0] if k == 0 else self.blend * x[:, k] + (1.0 - self.blend) * pred
            if joint_noise is not None and k > 0:  # on the fed-back joints
                f = self.config.feature_dim
                inp = torch.cat([inp[:, :f], inp[:, f:] + joint_noise[:, k]], 1)
            pred, hc = self.step(inp, hc)
            preds.append(pred)
            states.append(torch.cat(hc, dim=1))
        return torch.stack(preds, 1), torch.stack(states, 1)

    def _rollout_open_features(
        self, x: torch.Tensor, hc: tuple[torch.Tensor, torch.Tensor], joint_noise: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`rollout`'s predictions and states when the image features are measured at every step
        (``blend_features = 1``).

        What does not depend on the closed loop is computed for all steps in one matrix product: the
        features' share of the gates (``W_ih[:, :Df] f_t + b_ih + b_hh``) before the loop, the feature
        predictions from the stacked hidden states after it. The loop itself — the fed-back joints, the
        recurrence and the joint head — is :class:`ClosedLoopUnroll`, whose backward pass is written
        out (BPTT by hand) instead of recorded by autograd. The same values as :meth:`_rollout_blend`
        up to float rounding (the tests hold the two together, gradients included).
        """
        b, t, _ = x.shape
        f = self.config.feature_dim
        w_ih, w_hh = self.cell.weight_ih, self.cell.weight_hh
        bias = self.cell.bias_ih + self.cell.bias_hh
        w_head, b_head = self.head.weight, self.head.bias
        gates_f = torch.matmul(x[..., :f], w_ih[:, :f].T) + bias if f else bias.expand(b, t, -1)
        hh, cc, joints = ClosedLoopUnroll.apply(
            gates_f,
            x[..., f:],
            joint_noise,
            hc[0],
            hc[1],
            w_ih[:, f:].T,
            w_hh.T,
            w_head[f:].T,
            b_head[f:],
            self.config.blend_joints,
            self.config.residual,
        )
        out_f = torch.matmul(hh, w_head[:f].T) + b_head[:f]
        pred_f = x[..., :f] + out_f if self.config.residual else out_f
        return torch.cat([pred_f, joints], dim=-1), torch.cat([hh, cc], dim=-1)

    def loss(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, float]]:
        """``L_predict + lambda * L_constraint`` (Kase et al. 2019, eqs. for L_predict and L_constraint).

        Batch: ``x [B, T, D]`` inputs, ``y [B, T, D]`` targets (the next steps), ``mask [B, T]``,
        ``lengths [B]``, ``start [B]`` and ``end [B]`` initial-state indices of each unit's start and end,
        and optionally ``noise [B, 2H]``: training starts each unit from ``H0 + noise`` (``start_noise``),
        because closed loop a unit begins wherever the previous one ended, near but not at ``H0``.
        """
        p, states, final = self.rollout(
            batch["x"], batch["start"], batch["lengths"], batch.get("noise"), batch.get("joint_noise")
        )
        mask = batch["mask"].unsqueeze(-1)
        masked = (p - batch["y"]) ** 2 * mask
        steps = mask.sum().clamp_min(1)
        l_pred = masked.sum(-1).sum() / steps
        l_joint = masked[..., self.config.feature_dim :].sum() / steps
        metrics = {"predict": l_pred.item(), "joint_mse": l_joint.item() / self.config.joint_dim}
        if self.config.constraint == "none" or self.config.lam == 0:
            return l_pred, metrics
        if "bounds" in batch:  # chained units: the constraint at every boundary of the carried state
            at, state = boundary_states(states, batch["bounds"], batch["bound_state"])
            l_con = ((at - self.attractors()[state]) ** 2).sum(-1).mean()
        else:
            target = self.attractors()[batch["end"]]
            l_con = ((final - target) ** 2).sum(-1).mean()
        metrics["constraint"] = l_con.item()
        return l_pred + self.config.lam * l_con, metrics
