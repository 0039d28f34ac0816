"""Networks of the multi-agent actor-critic trainers: a shared actor, a centralised critic, value normalisation.

- ``Actor``: pi_theta(a | o_i) over the 5 meta-actions, one network shared by every CAV; the input is the
  CAV's local observation (optionally with its slot one-hot and its neighbours' shared intents). Unavailable
  actions get the logit ``MASKED_LOGIT`` (probability exactly 0 in float32), at sampling and in the update.
- ``Critic``: V_phi(s_i) on the agent-specific global state (all CAVs' observations, the CAV's own slot and
  observation).
- ``ValueNorm``: running mean / std of the value targets (EMA with debiasing, the official MAPPO's
  ``ValueNorm``); the critic learns normalised targets, GAE uses denormalised values.

Both networks: LayerNorm on the input, ReLU MLP, orthogonal init (gain sqrt 2 hidden, 0.01 policy head,
1 value head), zero biases.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

MASKED_LOGIT = -1e10  # logit of an unavailable action: exp underflows to exactly 0 in float32


def _orthogonal(layer: nn.Linear, gain: float) -> nn.Linear:
    nn.init.orthogonal_(layer.weight, gain=gain)
    nn.init.zeros_(layer.bias)
    return layer


def mlp(in_dim: int, hidden: tuple[int, ...], out_dim: int, out_gain: float) -> nn.Sequential:
    """LayerNorm(in) -> [Linear -> ReLU] * len(hidden) -> Linear, orthogonally initialised."""
    layers: list[nn.Module] = [nn.LayerNorm(in_dim)]
    d = in_dim
    for h in hidden:
        layers += [_orthogonal(nn.Linear(d, h), np.sqrt(2)), nn.ReLU()]
        d = h
    layers.append(_orthogonal(nn.Linear(d, out_dim), out_gain))
    return nn.Sequential(*layers)


def masked_logits(logits: torch.Tensor, avail: torch.Tensor) -> torch.Tensor:
    """``logits`` with ``MASKED_LOGIT`` where ``avail`` (same shape, 0/1 or bool) is 0."""
    return torch.where(avail.bool(), logits, torch.full_like(logits, MASKED_LOGIT))


class Actor(nn.Module):
    """Shared categorical policy; ``forward(obs (..., D), avail (..., 5)) -> masked logits (..., 5)``."""

    def __init__(self, obs_dim: int, hidden: tuple[int, ...] = (128, 128), n_actions: int = 5) -> None:
        super().__init__()
        self.net = mlp(obs_dim, hidden, n_actions, 0.01)

    def forward(self, obs: torch.Tensor, avail: torch.Tensor) -> torch.Tensor:
        return masked_logits(self.net(obs), avail)

    def evaluate(self, obs, avail, actions):
        """(log pi(actions), entropy, logits) under the masked policy."""
        dist = torch.distributions.Categorical(logits=self(obs, avail))
        return dist.log_prob(actions), dist.entropy(), dist.logits


class Critic(nn.Module):
    """Centralised value V(s_i); ``forward(share_obs (..., D)) -> (...)`` (normalised units)."""

    def __init__(self, share_dim: int, hidden: tuple[int, ...] = (128, 128)) -> None:
        super().__init__()
        self.net = mlp(share_dim, hidden, 1, 1.0)

    def forward(self, share_obs: torch.Tensor) -> torch.Tensor:
        return self.net(share_obs).squeeze(-1)


def sample_masked(logits: np.ndarray, rng: np.random.Generator | None = None,
                  uniforms: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Sample one action per row of masked ``logits (N, A)`` (float32, from :class:`Actor`) with ``rng``
    (``N`` uniform draws), or from given ``uniforms (N,)`` in [0, 1).

    Inverse-CDF sampling on the float64 softmax: an action of probability 0 (masked) is never drawn, since
    it adds an empty interval to the CDF; a draw that rounding pushes past the total takes the last action
    of positive probability. Returns (actions (N,), their log-probabilities (N,) computed as the update
    recomputes them, by ``torch.distributions.Categorical`` on the float32 logits)."""
    lg = np.asarray(logits, dtype=np.float64)
    p = np.exp(lg - lg.max(axis=-1, keepdims=True))
    cdf = np.cumsum(p, axis=-1)
    u = (rng.random(lg.shape[0]) if uniforms is None else np.asarray(uniforms, np.float64)) * cdf[:, -1]
    actions = (cdf <= u[:, None]).sum(axis=-1)
    last_positive = p.shape[-1] - 1 - np.argmax((p > 0)[:, ::-1], axis=-1)
    actions = np.minimum(actions, last_positive)
    actions = actions.astype(np.int64)
    dist = torch.distributions.Categorical(logits=torch.as_tensor(logits, dtype=torch.float32))
    return actions, dist.log_prob(torch.from_numpy(actions)).numpy()


class ValueNorm(nn.Module):
    """Running normaliser of value targets (the official MAPPO's ``ValueNorm``).

    With beta the EMA weight (0.99999), for each batch of targets y:

        m1 <- beta m1 + (1 - beta) mean(y);  m2 <- beta m2 + (1 - beta) mean(y^2);  w <- beta w + (1 - beta)
        mu = m1 / w,  var = max(m2 / w - mu^2, 1e-2)                  (debiased; variance clamped)
        normalize(y) = (y - mu) / sqrt(var),  denormalize(z) = z sqrt(var) + mu

    ``w`` corrects the bias towards the zero initial state (before any update: mu = 0, var = 1e-2 clamp
    does not apply because w = 0: the identity is used)."""

    VAR_MIN = 1e-2  # [units^2] lower clamp of the variance (the reference's epsilon)

    def __init__(self, beta: float = 0.99999) -> None:
        super().__init__()
        self.beta = float(beta)
        self.register_buffer("m1", torch.zeros((), dtype=torch.float64))
        self.register_buffer("m2", torch.zeros((), dtype=torch.float64))
        self.register_buffer("w", torch.zeros((), dtype=torch.float64))

    def mean_var(self) -> tuple[torch.Tensor, torch.Tensor]:
        if float(self.w) == 0.0:
            return torch.zeros((), dtype=torch.float64), torch.ones((), dtype=torch.float64)
        mu = self.m1 / self.w
        var = (self.m2 / self.w - mu * mu).clamp(min=self.VAR_MIN)
        return mu, var

    @torch.no_grad()
    def update(self, y: torch.Tensor) -> None:
        y = y.detach().to(torch.float64).reshape(-1)
        if not y.numel():
            return
        b = self.beta
        self.m1.mul_(b).add_((1 - b) * y.mean())
        self.m2.mul_(b).add_((1 - b) * (y * y).mean())
        self.w.mul_(b).add_(1 - b)

    def normalize(self, y: torch.Tensor) -> torch.Tensor:
        mu, var = self.mean_var()
        return ((y.to(torch.float64) - mu) / var.sqrt()).to(y.dtype)

    def denormalize(self, z: torch.Tensor) -> torch.Tensor:
        mu, var = self.mean_var()
        return (z.to(torch.float64) * var.sqrt() + mu).to(z.dtype)
