"""Losses over rows of weights, batched: what a landscape grid evaluates at each of its points.

The paper's two surfaces (Section 2.2) and, beside them, the losses the networks actually train on
(as the recording states them, see :func:`analysis.recorded.training_loss`):

* critic match loss (paper): mean_t (J(x_t, u_t; w) − y_t)²;
* critic training loss: mean_t ℓ(J(x_t, u_t; w) − y_t) with ℓ the Huber loss of threshold κ
  (``F.huber_loss(J, y, delta=κ)``: ½e² for |e| ≤ κ, κ(|e| − ½κ) otherwise) or ½e²;
* actor loss (paper): mean_x Ĵ(x, π_w(x)) under the final critic, frozen;
* actor training loss: the same plus ½ λ ‖w‖² over all actor weights and biases.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from analysis.errors import AnalysisError
from analysis.networks import MLPSpec, Workspace

#: Bytes of one float32 activation.
_FLOAT32_BYTES = 4


@dataclass(frozen=True)
class CriticResidual:
    """What a critic residual loss is made of, so that a grid can use its structure
    (:mod:`analysis.fastgrid`): the network, the (S, in) inputs, the (S,) TD targets and the recorded
    training loss (None: the paper's squared residual)."""

    spec: object  # MLPSpec or ProgramNetwork
    inputs: torch.Tensor
    targets: torch.Tensor
    training_loss: dict | None


@dataclass
class WeightLoss:
    """A loss over rows of a (G, D) float32 weight tensor, returning (G,), the activation bytes one
    row costs to evaluate (what chunking to a memory budget needs to know), what it is, in words, and
    (for the critic's losses) what it is made of."""

    fn: Callable[[torch.Tensor], torch.Tensor]
    point_bytes: int
    description: str = ""
    residual: CriticResidual | None = None

    def __call__(self, weights: torch.Tensor) -> torch.Tensor:
        return self.fn(weights)


def _critic_residual_loss(
    spec: MLPSpec,
    inputs: torch.Tensor,
    targets: torch.Tensor,
    per_sample: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    description: str,
    training_loss: dict | None = None,
) -> WeightLoss:
    """mean_t per_sample(J(x_t, u_t; w), y_t) for each row w, on ``inputs`` (S, 10), ``targets`` (S,)."""
    one_value_per_sample(spec)
    workspace = Workspace()

    def loss(weights: torch.Tensor) -> torch.Tensor:
        values = spec.forward(weights, inputs, workspace)[..., 0]  # (G, S)
        return per_sample(values, targets.expand_as(values)).mean(dim=1)

    return WeightLoss(
        loss,
        _FLOAT32_BYTES * len(inputs) * spec.activation_floats,
        description,
        CriticResidual(spec, inputs, targets, training_loss),
    )


def one_value_per_sample(critic_spec, where: str = "the critic") -> None:
    """Refuse a critic whose output is not one value per sample (it would be broadcast against the
    TD targets); ``where`` names it in the message."""
    if critic_spec.output_floats != 1:
        raise AnalysisError(
            f"{where} gives {critic_spec.output_floats} values per sample; a critic gives one"
        )


def critic_match_loss(spec: MLPSpec, inputs: torch.Tensor, targets: torch.Tensor) -> WeightLoss:
    """L(w) = mean_t (J(x_t, u_t; w) − y_t)² for each row w of a (G, D) critic-weight tensor, on the
    (state, action) ``inputs`` (S, 10) and recorded TD ``targets`` (S,)."""
    return _critic_residual_loss(
        spec,
        inputs,
        targets,
        lambda values, y: (values - y).square_(),
        "the paper's critic match loss, mean (J(x, u) − y)² over the recorded samples",
    )


def critic_training_loss(
    spec: MLPSpec, inputs: torch.Tensor, targets: torch.Tensor, training_loss: dict
) -> WeightLoss:
    """The critic's own training loss (``training_loss`` as recorded: ``{"kind": "huber", "kappa": κ}``
    or ``{"kind": "half_squared"}``), averaged over the same samples as :func:`critic_match_loss`."""
    kind = training_loss.get("kind")
    if kind == "huber":
        kappa = float(training_loss["kappa"])
        return _critic_residual_loss(
            spec,
            inputs,
            targets,
            lambda values, y: F.huber_loss(values, y, delta=kappa, reduction="none"),
            f"the critic's training loss, mean Huber(J(x, u) − y; κ = {kappa:g}) over the recorded samples",
            training_loss,
        )
    if kind == "half_squared":
        return _critic_residual_loss(
            spec,
            inputs,
            targets,
            lambda values, y: (values - y).square_().mul_(0.5),
            "the critic's training loss, mean ½(J(x, u) − y)² over the recorded samples",
            training_loss,
        )
    raise AnalysisError(f"unknown critic training loss {training_loss!r} (huber or half_squared)")


def actor_loss(
    spec: MLPSpec,
    states: torch.Tensor,
    critic_spec: MLPSpec,
    critic: torch.Tensor,
    *,
    objective: str = "cost",
) -> WeightLoss:
    """L(w) = mean_x Ĵ(x, π_w(x)) for each row w of a (G, D) actor-weight tensor, on probe ``states``
    (S, obs), under one frozen ``critic`` weight row (1, D_c). With ``objective="reward"`` the critic
    estimates a return, so L = −mean_x Q(x, π_w(x)): every surface reads "lower is better"."""
    one_value_per_sample(critic_spec)
    workspace = Workspace()
    sign = -1.0 if objective == "reward" else 1.0

    def loss(weights: torch.Tensor) -> torch.Tensor:
        actions = spec.forward(weights, states, workspace)  # (G, S, action)
        z = torch.cat([states.expand(len(weights), *states.shape), actions], dim=-1)
        g, s = z.shape[:2]
        values = critic_spec.forward(critic, z.reshape(1, g * s, -1), workspace)
        mean = values[0, :, 0].view(g, s).mean(dim=1)
        return mean if sign > 0 else -mean

    what = (
        "mean Ĵ(x, π(x))" if sign > 0 else "−mean Q(x, π(x)) (the critic's return, negated: lower is better)"
    )
    return WeightLoss(
        loss,
        _FLOAT32_BYTES
        * len(states)
        * (spec.activation_floats + critic_spec.input_floats + critic_spec.activation_floats),
        f"the paper's actor loss, {what} over the probe states, final critic frozen",
    )


def actor_training_loss(
    spec: MLPSpec, states: torch.Tensor, critic_spec: MLPSpec, critic: torch.Tensor, training_loss: dict
) -> WeightLoss:
    """The actor's own training loss (``training_loss`` as recorded: ``{"kind": "critic_value",
    "l2": λ}``): :func:`actor_loss` + ½ λ ‖w‖² over all actor weights and biases."""
    if training_loss.get("kind") != "critic_value":
        raise AnalysisError(f"unknown actor training loss {training_loss!r} (critic_value)")
    l2 = float(training_loss.get("l2", 0.0))
    value = actor_loss(spec, states, critic_spec, critic)

    def loss(weights: torch.Tensor) -> torch.Tensor:
        return value(weights) + 0.5 * l2 * weights.square().sum(dim=1)

    return WeightLoss(
        loss,
        value.point_bytes,
        f"the actor's training loss, mean Ĵ(x, π(x)) + ½·{l2:g}·‖w‖² over the probe states, "
        "final critic frozen",
    )


def actor_entropy_loss(
    distribution,
    states: torch.Tensor,
    noise: torch.Tensor,
    critic_spec: MLPSpec,
    critic: torch.Tensor,
    squash: dict,
    alpha: float,
    *,
    objective: str = "reward",
) -> WeightLoss:
    """SAC's actor loss with its entropy term, L(w) = mean_x [α log π_w(ã|x) ∓ Q(x, ã)] (− for
    rewards, + for costs), for each row w of a (G, D) actor-weight tensor.

    ``distribution``: the actor's recorded :class:`analysis.programs.Program` returning (mean,
    log_std) of u; ã = tanh(mean + exp(log_std)·ε)·scale + bias with the fixed standard-normal
    ``noise`` ε (S, act) — one draw per probe state, the same at every grid point, so the surface is
    smooth (common random numbers) — and log π(ã|x) = Σ_j [log N(ε_j) − log_std_j −
    log(scale_j (1 − tanh² u_j) + ε₀)] (``squash``: the layout's action_scale, action_bias and
    log_prob_epsilon ε₀, as SB3 and CleanRL compute it), under one frozen ``critic`` row (1, D_c)."""
    sign = -1.0 if objective == "reward" else 1.0
    workspace = Workspace()
    scale = torch.as_tensor(squash["action_scale"], dtype=torch.float32, device=states.device)
    bias = torch.as_tensor(squash["action_bias"], dtype=torch.float32, device=states.device)
    eps0 = float(squash["log_prob_epsilon"])
    gauss = (-0.5 * noise.square() - 0.5 * math.log(2 * math.pi)).sum(dim=1)  # (S,) log N(ε)

    def loss(weights: torch.Tensor) -> torch.Tensor:
        mean, log_std = distribution.forward(weights, states, output=None)  # (G, S, act) each
        u = mean + log_std.exp() * noise
        squashed = torch.tanh(u)
        log_pi = gauss - log_std.sum(dim=2) - torch.log(scale * (1 - squashed.square()) + eps0).sum(dim=2)
        actions = squashed * scale + bias
        z = torch.cat([states.expand(len(weights), *states.shape), actions], dim=-1)
        g, s = z.shape[:2]
        q = critic_spec.forward(critic, z.reshape(1, g * s, -1), workspace)[0, :, 0].view(g, s)
        return (alpha * log_pi + sign * q).mean(dim=1)

    per_sample = 3 * distribution.activations + critic_spec.input_floats + critic_spec.activation_floats
    q_words = "− Q(x, ã)" if sign < 0 else "+ Ĵ(x, ã)"
    return WeightLoss(
        loss,
        _FLOAT32_BYTES * len(states) * per_sample,
        f"SAC's actor loss with its entropy term, mean α log π(ã|x) {q_words} (α = {alpha:.4g}, "
        "ã = the squashed Gaussian action at a fixed noise draw per probe state) over the probe states, "
        "final critic frozen",
    )
