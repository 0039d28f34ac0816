"""One typed config per run (``TrainConfig``), from the command line or in code; every check names its field.

``python -m trainers.train --help`` lists the fields with their help lines. Defaults that depend on the
algorithm (``None`` below) are resolved by :meth:`TrainConfig.resolved`:

    algo       shield  intents  lr      critic_lr  value_coef
    mappo      off     False    5e-4    5e-4       1.0
    mappo-pis  sem     True     5e-4    5e-4       1.0
    maa2c      off     False    7e-4    7e-4       0.5
    maacktr    off     False    0.25    0.25       0.5     (K-FAC learning rates, one K-FAC per network)
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from dataclasses import dataclass, field, fields
from typing import get_type_hints

from trainers.algos import ALGOS

MODES = ("easy", "hard")
TRAFFIC = ("homogeneous", "heterogeneous", "released")
REWARDS = ("global", "agent")
SIMS = ("reference", "fast")

ALGO_DEFAULTS = {
    "mappo": {"shield": "off", "intents": False, "lr": 5e-4, "critic_lr": 5e-4, "value_coef": 1.0},
    "mappo-pis": {"shield": "sem", "intents": True, "lr": 5e-4, "critic_lr": 5e-4, "value_coef": 1.0},
    "maa2c": {"shield": "off", "intents": False, "lr": 7e-4, "critic_lr": 7e-4, "value_coef": 0.5},
    "maacktr": {"shield": "off", "intents": False, "lr": 0.25, "critic_lr": 0.25, "value_coef": 0.5},
}


@dataclass
class TrainConfig:
    """A training run. Units: steps are env decisions (0.2 s of simulated time each)."""

    algo: str = "mappo"
    """mappo | mappo-pis | maa2c | maacktr"""
    out: str = "runs/run"
    """run folder: config.json, TensorBoard events (tb/), checkpoints (checkpoints/)"""
    seed: int = 0
    """seed of everything (networks, envs, shields, action sampling)"""
    mode: str = "easy"
    """easy (1-3 CAVs + 1-3 HVs) | hard (3-6 + 3-6)"""
    traffic: str = "homogeneous"
    """homogeneous | heterogeneous | released (HV styles)"""
    sim: str = "reference"
    """reference (highway-env) | fast (shieldpis.envs.fast_merge, batched; evaluation stays on reference)"""
    steps: int = 2_000_000
    """env steps to train for (the run stops at the first update that reaches it)"""
    shield: str | None = None
    """off, or a registered shield name (none, sem, ...); default by algo"""
    intents: bool | None = None
    """observe neighbours' shared intents (IGM); default by algo"""
    agent_id: bool = True
    """slot one-hot in the actor input"""
    safety_distance: float = 0.0
    """the shield's safety distance [m] (boxes grown by it; 0: the shield's default)"""
    intervention_penalty: float = 0.0
    """reward penalty per shield intervention (before reward_scale)"""
    reward: str = "global"
    """global (the env's mean CAV reward) | agent (each CAV's own)"""
    reward_scale: float = 0.05
    """rewards are multiplied by this"""
    n_envs: int = 8
    """parallel envs"""
    n_steps: int = 125
    """decisions per env per update (batch = n_envs * n_steps env steps)"""
    gamma: float = 0.99
    """discount"""
    gae_lambda: float = 0.95
    """GAE lambda"""
    lr: float | None = None
    """actor learning rate (K-FAC: its lr); default by algo"""
    critic_lr: float | None = None
    """critic learning rate; default by algo"""
    ppo_epochs: int = 10
    """MAPPO epochs per batch"""
    num_minibatch: int = 1
    """MAPPO mini-batches per epoch"""
    clip: float = 0.2
    """PPO ratio clip (and value clip)"""
    value_clip: bool = True
    """clip the value loss (MAPPO)"""
    huber_delta: float = 10.0
    """Huber loss delta of the value loss"""
    entropy_coef: float = 0.01
    """entropy bonus coefficient"""
    value_coef: float | None = None
    """value loss coefficient; default by algo"""
    max_grad_norm: float = 10.0
    """gradient-norm clip"""
    kfac_kl_clip: float = 0.001
    """K-FAC trust region on the predicted KL"""
    kfac_damping: float = 0.01
    """K-FAC Tikhonov damping"""
    kfac_stat_decay: float = 0.0
    """K-FAC running-average weight of old factor statistics (ACKTR's 0.99 lags the policy, see docs/training.md)"""
    hidden: list[int] = field(default_factory=lambda: [128, 128])
    """hidden layer widths"""
    ray: bool = False
    """collect rollouts on Ray actors"""
    ray_workers: int = 2
    """Ray rollout actors (each holds n_envs / ray_workers envs)"""
    ray_address: str | None = None
    """Ray cluster address (auto: a running cluster); default: start a local Ray"""
    checkpoint_every: int = 10
    """updates between checkpoints (and one at the end)"""
    keep_checkpoints: int = 3
    """checkpoints kept"""
    init_from: str | None = None
    """continue from this run's last checkpoint (networks, optimisers, normaliser), e.g. easy -> hard"""
    resume: bool = False
    """resume this run (out) from its last checkpoint"""
    eval_every: int = 0
    """training episodes between evaluations of the deterministic policy on fixed seeded episodes (0: none)"""
    eval_episodes: int = 3
    """episodes per periodic evaluation (fast simulator, seeds EVAL_SEED, EVAL_SEED + 1, ...)"""
    progress: bool = True
    """tqdm progress bar"""
    torch_threads: int = 1
    """torch CPU threads"""

    def resolved(self) -> TrainConfig:
        """A copy with the per-algo defaults filled in, validated (ValueError naming the field)."""
        if self.algo not in ALGOS:
            raise ValueError(f"algo: must be one of {list(ALGOS)}, got {self.algo!r}")
        d = dataclasses.asdict(self)
        for k, v in ALGO_DEFAULTS[self.algo].items():
            if d[k] is None:
                d[k] = v
        cfg = TrainConfig(**d)
        cfg.validate()
        return cfg

    def validate(self) -> None:
        from shieldpis.shields import registered_shields

        for name, allowed in (("mode", MODES), ("traffic", TRAFFIC), ("reward", REWARDS), ("sim", SIMS)):
            if getattr(self, name) not in allowed:
                raise ValueError(f"{name}: must be one of {list(allowed)}, got {getattr(self, name)!r}")
        if self.shield != "off" and self.shield not in registered_shields():
            raise ValueError(f"shield: must be off or one of {registered_shields()}, got {self.shield!r}")
        for name, v in (("eval_every", self.eval_every), ("eval_episodes", self.eval_episodes - 1)):
            if v < 0:
                raise ValueError(f"{name}: must be {'non-negative' if name == 'eval_every' else 'positive'}, "
                                 f"got {getattr(self, name)}")
        for name in ("steps", "n_envs", "n_steps", "ppo_epochs", "num_minibatch", "ray_workers",
                     "checkpoint_every", "keep_checkpoints", "torch_threads"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}: must be a positive integer, got {getattr(self, name)}")
        if self.num_minibatch > self.n_envs * self.n_steps:
            raise ValueError(f"num_minibatch: more mini-batches ({self.num_minibatch}) than samples per update")
        for name, low, high in (("gamma", 0.0, 1.0), ("gae_lambda", 0.0, 1.0), ("clip", 0.0, 10.0),
                                ("kfac_stat_decay", 0.0, 1.0)):
            v = getattr(self, name)
            if not low <= v <= high:
                raise ValueError(f"{name}: must be in [{low}, {high}], got {v}")
        for name in ("lr", "critic_lr", "reward_scale", "huber_delta", "max_grad_norm", "kfac_kl_clip"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}: must be positive, got {getattr(self, name)}")
        for name in ("entropy_coef", "value_coef", "intervention_penalty", "kfac_damping"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name}: must be non-negative, got {getattr(self, name)}")
        if not 0 <= self.safety_distance <= 50:
            raise ValueError(f"safety_distance: must be in [0, 50] m, got {self.safety_distance}")
        if self.safety_distance and self.shield in ("off", "none"):
            raise ValueError(f"safety_distance: needs a correcting shield, got shield {self.shield!r}")
        if not self.hidden or any(h < 1 for h in self.hidden):
            raise ValueError(f"hidden: must be positive layer widths, got {self.hidden}")
        if self.resume and self.init_from:
            raise ValueError("init_from: cannot be combined with resume (a resumed run keeps its own start)")

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), indent=2)

    @classmethod
    def from_dict(cls, d: dict) -> TrainConfig:
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"{unknown[0]}: unknown config field")
        return cls(**d)


class _Parser(argparse.ArgumentParser):
    """argparse that reports a bad argument in one line on stderr and exits 2."""

    def error(self, message):
        sys.stderr.write(f"{self.prog}: error: {message}\n")
        raise SystemExit(2)


def _bool(text: str) -> bool:
    t = text.lower()
    if t in ("1", "true", "yes", "on"):
        return True
    if t in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected true/false, got {text!r}")


def _flag_name(name: str) -> str:
    return "--" + name.replace("_", "-")


def build_parser(prog: str = "python -m trainers.train") -> argparse.ArgumentParser:
    """One option per TrainConfig field (``--n-envs``; booleans also as ``--flag`` / ``--no-flag``)."""
    p = _Parser(prog=prog, description="Train MAPPO / MAPPO-PIS / MAA2C / MAACKTR on the paper's merge.")
    hints = get_type_hints(TrainConfig)
    docs = _field_docs()
    for f in fields(TrainConfig):
        t = hints[f.name]
        flag = _flag_name(f.name)
        help_ = docs.get(f.name, "")
        if t in (bool, bool | None):
            p.add_argument(flag, dest=f.name, nargs="?", const=True, type=_bool, default=argparse.SUPPRESS,
                           help=help_)
            p.add_argument("--no-" + f.name.replace("_", "-"), dest=f.name, action="store_false",
                           default=argparse.SUPPRESS)
        elif f.name == "hidden":
            p.add_argument(flag, dest=f.name, type=int, nargs="+", default=argparse.SUPPRESS, help=help_)
        else:
            base = {int: int, float: float, str: str, int | None: int, float | None: float, str | None: str}[t]
            p.add_argument(flag, dest=f.name, type=base, default=argparse.SUPPRESS, help=help_)
    p.add_argument("--no-igm", dest="intents", action="store_false", default=argparse.SUPPRESS,
                   help="ablation: no intent sharing (same as --no-intents)")
    return p


def _field_docs() -> dict[str, str]:
    """The docstring under each field, from the source."""
    import ast
    import inspect

    tree = ast.parse(inspect.getsource(TrainConfig))
    body = tree.body[0].body
    out = {}
    for a, b in zip(body, body[1:]):
        if isinstance(a, ast.AnnAssign) and isinstance(b, ast.Expr) and isinstance(b.value, ast.Constant):
            out[a.target.id] = str(b.value.value)
    return out


def parse_args(argv: list[str] | None = None) -> tuple[TrainConfig, set[str]]:
    """(config, the names of the fields given on the command line)."""
    ns = vars(build_parser().parse_args(argv))
    return TrainConfig(**ns), set(ns)
