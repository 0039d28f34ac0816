"""Shipped policies: trained actors that play the reference env as ``policy(obs, info) -> actions``.

    from shieldpis.policy import load
    policy = load("t1-mappo-pis-hard-s0")          # `python -m trainers.policy list` shows the names
    env = ShieldWrapper(gym.make("shieldpis/Merge-v0", config=policy.env_config), "sem")
    obs, info = env.reset(seed=0)
    while True:
        obs, reward, terminated, truncated, info = env.step(policy(obs, info))
        if terminated or truncated:
            break

A policy is a folder ``policies/<name>/`` with ``actor.npz`` (the actor's weights, float32) and ``policy.json``
(what rebuilds it: the observation layout, the hidden widths, what it was trained on). This module runs the
actor in numpy, so playing a policy needs no torch; ``trainers.policy.load`` gives the same policy with the
torch actor it was trained as (the two are tested to agree).

The actor (``trainers.nets.Actor``): LayerNorm(obs) -> [Linear -> ReLU] x hidden -> Linear -> 5 logits,
unavailable actions masked. Its input for CAV slot i of ``n_slots`` (the CAVs in ``controlled_vehicles``
order, the rest padding):

    [ kinematics (the CAV's 5 x 5 observation, flattened) | slot one-hot (if agent_id) | shared intents ]

Shared intents (MAPPO-PIS, ``intents``): for the ``INTENT_NEIGHBOURS`` other CAVs nearest to i (by current
distance), [1, (x_j(t_k) - x_i) / 150, (y_j(t_k) - y_i) / 12 for t_k in INTENT_SAMPLES]: positions of the
intent j shared at the last decision (the final trajectories of the shield's last correction, at samples 6,
15 and 24) relative to i's current position; zeros for a missing neighbour and at an episode's first
decision. The policy reads them from ``info``: ``info["agents_positions"]`` (the CAVs' current positions) and
``info["shield"]["intents"]`` (each CAV's shared intent, ``(n, samples, 2)``, which
:class:`shieldpis.wrappers.ShieldWrapper` reports; ``ShieldWrapper(env, "none")`` gives the IGM's intents
without correcting anything). A policy that observes intents, played where none are shared (a bare env),
sees zeros there, as at the first decision of an episode; ``Policy.needs_intents`` tells which policies do.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

N_ACTIONS = 5
KIN_ROWS, KIN_FEATURES = 5, 5  # the env's Kinematics observation: 5 vehicles x (presence, x, y, vx, vy)
KIN_DIM = KIN_ROWS * KIN_FEATURES
INTENT_NEIGHBOURS = 2  # [-] neighbours whose intents a CAV observes
INTENT_SAMPLES = (6, 15, 24)  # [samples] of the shared intent (3 samples per decision)
INTENT_SCALE = (150.0, 12.0)  # [m] x and y scaling, the observation's features_range
INTENT_DIM = INTENT_NEIGHBOURS * (1 + 2 * len(INTENT_SAMPLES))
LAYER_NORM_EPS = 1e-5  # torch.nn.LayerNorm's default
MASKED_LOGIT = -1e10  # logit of an unavailable action (trainers.nets)

ACTOR_FILE, META_FILE = "actor.npz", "policy.json"
SCHEMA = "shieldpis.policy/1"


def policy_dir() -> Path:
    """Where shipped policies live: ``$SHIELDPIS_POLICIES``, else ``policies/`` of the repository."""
    env = os.environ.get("SHIELDPIS_POLICIES")
    return Path(env) if env else Path(__file__).resolve().parents[1] / "policies"


def intent_features(n_slots: int, n: int, info: dict) -> np.ndarray:
    """The shared-intent block (n_slots, INTENT_DIM) of the actor's input from ``info`` (module docstring)."""
    feats = np.zeros((n_slots, INTENT_DIM), np.float32)
    shared = (info.get("shield") or {}).get("intents")
    if shared is None or n < 2:
        return feats
    if "agents_positions" not in info:
        raise ValueError("info: agents_positions missing (the policy observes shared intents; play it on "
                         "shieldpis/Merge-v0)")
    pos = np.asarray(info["agents_positions"], np.float64).reshape(n, 2)
    traj = np.asarray(shared, np.float64)
    if traj.ndim != 3 or traj.shape[0] != n or traj.shape[2] < 2:
        raise ValueError(f"info: shield intents must be (n_cavs={n}, samples, 2), got shape {traj.shape}")
    xy = traj[:, [min(k, traj.shape[1] - 1) for k in INTENT_SAMPLES], :2]  # (n, S, 2)
    return neighbour_intents(n_slots, pos, xy)


def neighbour_intents(n_slots: int, pos: np.ndarray, intent_xy: np.ndarray) -> np.ndarray:
    """(n_slots, INTENT_DIM) from the CAVs' positions ``pos (n, 2)`` and intents ``intent_xy (n, S, 2)``."""
    n = len(pos)
    out = np.zeros((n_slots, INTENT_DIM), np.float32)
    if n < 2:
        return out
    scale = np.array(INTENT_SCALE)
    dist = np.linalg.norm(pos[:, None] - pos[None], axis=-1)  # (n, n)
    np.fill_diagonal(dist, np.inf)
    w = 1 + 2 * len(INTENT_SAMPLES)
    for i in range(n):
        for m, j in enumerate(np.argsort(dist[i], kind="stable")[: min(INTENT_NEIGHBOURS, n - 1)]):
            out[i, m * w] = 1.0
            out[i, m * w + 1: (m + 1) * w] = ((intent_xy[j] - pos[i]) / scale).reshape(-1)
    return out


class Policy:
    """A shipped actor: ``policy(obs, info) -> tuple of action codes`` (one per CAV, deterministic: the most
    probable available action; ``deterministic=False`` samples with the policy's own generator)."""

    def __init__(self, name: str, weights: dict[str, np.ndarray], meta: dict, deterministic: bool = True,
                 seed: int = 0) -> None:
        self.name, self.weights, self.meta = name, weights, meta
        self.deterministic = deterministic
        self.rng = np.random.default_rng(seed)
        self.n_slots = int(meta["n_slots"])

    @property
    def env_config(self) -> dict:
        """The reference env's config of the scenario this policy was trained on."""
        return {"mode": self.meta["mode"], "traffic": self.meta["traffic"]}

    @property
    def needs_intents(self) -> bool:
        return bool(self.meta["intents"])

    def __repr__(self) -> str:
        m = self.meta
        return f"Policy({self.name!r}: {m['algo']}, {m['mode']}/{m['traffic']}, seed {m['seed']})"

    def features(self, obs, info: dict) -> tuple[np.ndarray, np.ndarray, int]:
        """(the actor's input (n_slots, obs_dim), the action masks (n_slots, 5), the number of CAVs)."""
        obs = list(obs) if isinstance(obs, (tuple, list)) else [obs]
        n = len(obs)
        if not 1 <= n <= self.n_slots:
            raise ValueError(f"obs: {n} CAVs, the policy has {self.n_slots} slots")
        kin = np.zeros((self.n_slots, KIN_DIM), np.float32)
        try:
            kin[:n] = np.stack([np.asarray(o, np.float32).reshape(KIN_DIM) for o in obs])
        except ValueError:
            raise ValueError(f"obs: each CAV's observation must have {KIN_ROWS} x {KIN_FEATURES} numbers") from None
        parts = [kin]
        if self.meta["agent_id"]:
            parts.append(np.eye(self.n_slots, dtype=np.float32))
        if self.needs_intents:
            parts.append(intent_features(self.n_slots, n, info))
        avail = np.ones((self.n_slots, N_ACTIONS), np.float32)
        if "action_mask" in info:
            avail[:n] = np.asarray(info["action_mask"], np.float32).reshape(n, N_ACTIONS)
        return np.concatenate(parts, axis=1), avail, n

    def logits(self, x: np.ndarray, avail: np.ndarray) -> np.ndarray:
        """The masked logits (..., 5), float32, as ``trainers.nets.Actor`` computes them."""
        w = self.weights
        x = np.asarray(x, np.float32)
        mean = x.mean(-1, keepdims=True)
        var = ((x - mean) ** 2).mean(-1, keepdims=True)
        h = (x - mean) / np.sqrt(var + np.float32(LAYER_NORM_EPS)) * w["net.0.weight"] + w["net.0.bias"]
        k = 1
        while f"net.{k + 2}.weight" in w:  # hidden layers: Linear at k, ReLU at k + 1
            h = np.maximum(h @ w[f"net.{k}.weight"].T + w[f"net.{k}.bias"], np.float32(0))
            k += 2
        out = h @ w[f"net.{k}.weight"].T + w[f"net.{k}.bias"]
        return np.where(np.asarray(avail) > 0, out, np.float32(MASKED_LOGIT)).astype(np.float32)

    def __call__(self, obs, info: dict) -> tuple[int, ...]:
        x, avail, n = self.features(obs, info)
        logits = self.logits(x, avail)[:n]
        if self.deterministic:
            return tuple(int(a) for a in logits.argmax(axis=-1))
        z = logits.astype(np.float64) - logits.max(-1, keepdims=True)
        p = np.exp(z)
        p /= p.sum(-1, keepdims=True)
        return tuple(int(self.rng.choice(N_ACTIONS, p=row)) for row in p)


def _folder(name: str | os.PathLike, root: str | os.PathLike | None = None) -> Path:
    path = Path(name)
    if (path / META_FILE).is_file():
        return path
    base = Path(root) if root is not None else policy_dir()
    if not isinstance(name, str) or "/" in name or not (base / name / META_FILE).is_file():
        known = ", ".join(available(base)) or "none"
        raise ValueError(f"policy: no shipped policy named {str(name)!r} in {base} (shipped: {known})")
    return base / name


def read(name: str | os.PathLike, root: str | os.PathLike | None = None) -> tuple[str, dict, dict]:
    """(name, weights, meta) of the policy ``name`` (a shipped name or a policy folder)."""
    folder = _folder(name, root)
    meta = json.loads((folder / META_FILE).read_text())
    if meta.get("schema") != SCHEMA:
        raise ValueError(f"schema: {folder / META_FILE} is not a {SCHEMA} file")
    with np.load(folder / ACTOR_FILE) as data:
        weights = {k: data[k].astype(np.float32) for k in data.files}
    return folder.name, weights, meta


def load(name: str | os.PathLike, deterministic: bool = True, seed: int = 0,
         root: str | os.PathLike | None = None) -> Policy:
    """The shipped policy ``name`` (or a policy folder) as a numpy :class:`Policy`."""
    pname, weights, meta = read(name, root)
    return Policy(pname, weights, meta, deterministic=deterministic, seed=seed)


def available(root: str | os.PathLike | None = None) -> list[str]:
    """The names of the shipped policies."""
    base = Path(root) if root is not None else policy_dir()
    return sorted(p.parent.name for p in base.glob(f"*/{META_FILE}")) if base.is_dir() else []


__all__ = ["INTENT_DIM", "INTENT_NEIGHBOURS", "INTENT_SAMPLES", "INTENT_SCALE", "KIN_DIM", "Policy", "available",
           "intent_features", "load", "neighbour_intents", "policy_dir", "read"]
