"""The updates: MAPPO, MAA2C and MAACKTR on the same actor, critic, value normaliser and batch.

Common to all three (one call of :meth:`Learner.update` per batch):

1. values V(s) of every stored state, of the state after the rollout, and of the final state of every
   truncated episode (time limit: bootstrapped), denormalised with the value normaliser;
2. GAE (gamma, lambda) per CAV slot; value targets R = A + V;
3. only the active agent-steps (real CAVs, not padding) enter the losses; advantages are normalised over
   them;
4. the policy terms use the *proposed* action and the log-prob it was sampled with, and the stored action
   mask (the shield is part of the environment; see ``docs/training.md``).

- **MAPPO**: ``ppo_epochs`` passes over ``num_minibatch`` mini-batches; clipped surrogate
  min(rho A, clip(rho, 1 - eps, 1 + eps) A) with rho = pi(a|o) / pi_old(a|o); clipped value loss
  max(huber(R~ - V), huber(R~ - V_clip)) on normalised targets R~, V_clip = V_old + clip(V - V_old, +-eps);
  entropy bonus; separate Adam optimisers and gradient-norm clipping for actor and critic.
- **MAA2C**: one gradient step per batch, -log pi(a|o) A - c_H H + c_V huber(R~ - V), RMSprop.
- **MAACKTR**: the MAA2C loss with the K-FAC natural gradient (:mod:`trainers.kfac`), one K-FAC per network
  (so the KL trust region bounds the policy's step by itself); the Fisher statistics come from actions
  sampled from the current policy and a value target perturbed by unit Gaussian noise.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from trainers.buffer import compute_gae
from trainers.kfac import KFAC
from trainers.nets import Actor, Critic, ValueNorm

ALGOS = ("mappo", "mappo-pis", "maa2c", "maacktr")


def huber(x: torch.Tensor, delta: float) -> torch.Tensor:
    a = x.abs()
    return torch.where(a <= delta, 0.5 * x * x, delta * (a - 0.5 * delta))


def explained_variance(pred: np.ndarray, target: np.ndarray) -> float:
    """1 - Var(target - pred) / Var(target) (nan when the target is constant)."""
    var = np.var(target)
    return float("nan") if var == 0 else float(1 - np.var(target - pred) / var)


class Learner:
    """Actor, critic, value normaliser and the optimisers of one algorithm; ``update(batch) -> metrics``."""

    def __init__(self, cfg, obs_dim: int, share_dim: int) -> None:
        self.cfg = cfg
        hidden = tuple(cfg.hidden)
        self.actor = Actor(obs_dim, hidden)
        self.critic = Critic(share_dim, hidden)
        self.value_norm = ValueNorm()
        self.kind = "mappo" if cfg.algo in ("mappo", "mappo-pis") else cfg.algo
        if self.kind == "mappo":
            self.optims = {"actor": torch.optim.Adam(self.actor.parameters(), lr=cfg.lr, eps=1e-5),
                           "critic": torch.optim.Adam(self.critic.parameters(), lr=cfg.critic_lr, eps=1e-5)}
        elif self.kind == "maa2c":
            self.optims = {"actor": torch.optim.RMSprop(self.actor.parameters(), lr=cfg.lr, alpha=0.99, eps=1e-5),
                           "critic": torch.optim.RMSprop(self.critic.parameters(), lr=cfg.critic_lr, alpha=0.99,
                                                         eps=1e-5)}
        elif self.kind == "maacktr":
            # one K-FAC per network: each step's predicted-KL bound holds for the policy on its own
            kfac = dict(kl_clip=cfg.kfac_kl_clip, damping=cfg.kfac_damping, stat_decay=cfg.kfac_stat_decay)
            self.optims = {"actor": KFAC([self.actor], lr=cfg.lr, **kfac),
                           "critic": KFAC([self.critic], lr=cfg.critic_lr, **kfac)}
        else:
            raise ValueError(f"algo: must be one of {list(ALGOS)}, got {cfg.algo!r}")

    # ------------------------------------------------------------------ state

    def state_dict(self) -> dict:
        return {"actor": self.actor.state_dict(), "critic": self.critic.state_dict(),
                "value_norm": self.value_norm.state_dict(),
                "optims": {k: o.state_dict() for k, o in self.optims.items()}}

    def load_state_dict(self, state: dict) -> None:
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.value_norm.load_state_dict(state["value_norm"])
        if set(state["optims"]) != set(self.optims):
            raise ValueError(f"init_from: optimiser state of {sorted(state['optims'])}, this algo has "
                             f"{sorted(self.optims)}")
        for k, o in self.optims.items():
            o.load_state_dict(state["optims"][k])

    # ------------------------------------------------------------------ advantages

    @torch.no_grad()
    def advantages(self, b: dict) -> dict:
        """Values, GAE advantages and targets of a batch (time-major numpy, see trainers.buffer)."""
        cfg = self.cfg
        denorm = self.value_norm.denormalize
        v_norm = self.critic(torch.from_numpy(b["share_obs"]))  # (T, E, N) normalised
        values = denorm(v_norm).numpy().astype(np.float64)
        v_last = denorm(self.critic(torch.from_numpy(b["last_share_obs"]))).numpy().astype(np.float64)
        next_values = np.concatenate([values[1:], v_last[None]], axis=0)
        trunc = b["truncated"] > 0  # (T, E)
        if trunc.any():
            v_trunc = denorm(self.critic(torch.from_numpy(b["trunc_share_obs"][trunc]))).numpy()
            next_values[trunc] = v_trunc
        n = b["rewards"].shape[-1]
        term = np.repeat(b["terminated"][..., None], n, axis=-1)
        done = np.repeat(np.maximum(b["terminated"], b["truncated"])[..., None], n, axis=-1)
        adv, ret = compute_gae(b["rewards"].astype(np.float64), values, next_values, term, done, cfg.gamma,
                               cfg.gae_lambda)
        return {"values": values, "v_norm": v_norm.numpy(), "adv": adv, "returns": ret}

    # ------------------------------------------------------------------ update

    def update(self, b: dict) -> dict:
        a = self.advantages(b)
        act = b["active"].reshape(-1) > 0
        flat = {k: torch.from_numpy(np.ascontiguousarray(b[k].reshape(-1, *b[k].shape[3:])[act]))
                for k in ("obs", "share_obs", "avail", "actions", "logp")}
        adv = a["adv"].reshape(-1)[act]
        adv = (adv - adv.mean()) / (adv.std() + 1e-8)
        flat["adv"] = torch.as_tensor(adv, dtype=torch.float32)
        flat["returns"] = torch.as_tensor(a["returns"].reshape(-1)[act], dtype=torch.float32)
        flat["v_norm"] = torch.as_tensor(a["v_norm"].reshape(-1)[act], dtype=torch.float32)
        if self.kind == "mappo":
            metrics = self._ppo(flat)
        else:
            metrics = self._a2c(flat, kfac=self.kind == "maacktr")
        metrics["explained_variance"] = explained_variance(a["values"].reshape(-1)[act], a["returns"].reshape(-1)[act])
        metrics["value_mean"] = float(a["values"].reshape(-1)[act].mean())
        return metrics

    def _value_loss(self, values, v_old, returns, clip: float | None):
        self.value_norm.update(returns)
        target = self.value_norm.normalize(returns)
        loss = huber(target - values, self.cfg.huber_delta)
        if clip is not None:
            v_clip = v_old + (values - v_old).clamp(-clip, clip)
            loss = torch.max(loss, huber(target - v_clip, self.cfg.huber_delta))
        return loss.mean()

    def _ppo(self, f: dict) -> dict:
        cfg = self.cfg
        m = len(f["adv"])
        sums: dict[str, float] = {}
        count = 0
        for _ in range(cfg.ppo_epochs):
            perm = torch.randperm(m)
            for idx in perm.tensor_split(cfg.num_minibatch):
                logp, ent, _ = self.actor.evaluate(f["obs"][idx], f["avail"][idx], f["actions"][idx])
                log_ratio = logp - f["logp"][idx]
                ratio = log_ratio.exp()
                adv = f["adv"][idx]
                surr = torch.min(ratio * adv, ratio.clamp(1 - cfg.clip, 1 + cfg.clip) * adv)
                policy_loss = -surr.mean()
                entropy = ent.mean()
                self._step_actor(policy_loss - cfg.entropy_coef * entropy)
                values = self.critic(f["share_obs"][idx])
                value_loss = self._value_loss(values, f["v_norm"][idx], f["returns"][idx],
                                              cfg.clip if cfg.value_clip else None)
                self._step_critic(cfg.value_coef * value_loss)
                with torch.no_grad():
                    stats = {"policy_loss": policy_loss.item(), "value_loss": value_loss.item(),
                             "entropy": entropy.item(),
                             "approx_kl": ((ratio - 1) - log_ratio).mean().item(),
                             "clipfrac": ((ratio - 1).abs() > cfg.clip).float().mean().item()}
                for k, v in stats.items():
                    sums[k] = sums.get(k, 0.0) + v
                count += 1
        return {k: v / count for k, v in sums.items()}

    def _step_actor(self, loss):
        opt = self.optims["actor"]
        opt.zero_grad()
        loss.backward()
        nn.utils.clip_grad_norm_(self.actor.parameters(), self.cfg.max_grad_norm)
        opt.step()

    def _step_critic(self, loss):
        opt = self.optims["critic"]
        opt.zero_grad()
        loss.backward()
        nn.utils.clip_grad_norm_(self.critic.parameters(), self.cfg.max_grad_norm)
        opt.step()

    def _a2c(self, f: dict, kfac: bool) -> dict:
        cfg = self.cfg
        if kfac:
            a_opt: KFAC = self.optims["actor"]
            c_opt: KFAC = self.optims["critic"]
            if a_opt.capture_due:
                a_opt.zero_grad()
                c_opt.zero_grad()
                with a_opt.capture(), c_opt.capture():
                    logits = self.actor(f["obs"], f["avail"])
                    dist = torch.distributions.Categorical(logits=logits)
                    sampled = dist.sample()
                    pg_fisher = -dist.log_prob(sampled).mean()
                    values = self.critic(f["share_obs"])
                    noisy = values.detach() + torch.randn_like(values)
                    vf_fisher = -(values - noisy).pow(2).mean()
                    (pg_fisher + vf_fisher).backward()
        logp, ent, logits = self.actor.evaluate(f["obs"], f["avail"], f["actions"])
        policy_loss = -(logp * f["adv"]).mean()
        entropy = ent.mean()
        values = self.critic(f["share_obs"])
        value_loss = self._value_loss(values, f["v_norm"], f["returns"], None)
        loss = policy_loss - cfg.entropy_coef * entropy + cfg.value_coef * value_loss
        if kfac:
            a_opt.zero_grad()
            c_opt.zero_grad()
            loss.backward()
            a_opt.step()
            c_opt.step()
        else:
            for o in self.optims.values():
                o.zero_grad()
            loss.backward()
            nn.utils.clip_grad_norm_(self.actor.parameters(), cfg.max_grad_norm)
            nn.utils.clip_grad_norm_(self.critic.parameters(), cfg.max_grad_norm)
            for o in self.optims.values():
                o.step()
        with torch.no_grad():
            new_logp, _, _ = self.actor.evaluate(f["obs"], f["avail"], f["actions"])
            log_ratio = new_logp - f["logp"]
            kl = ((log_ratio.exp() - 1) - log_ratio).mean().item()
        return {"policy_loss": policy_loss.item(), "value_loss": value_loss.item(), "entropy": entropy.item(),
                "approx_kl": kl, "clipfrac": 0.0}
