"""Shipped policies: trained actors in the repository, loaded as ``policy(obs, info) -> actions``.

    from trainers.policy import load
    policy = load("t1-mappo-pis-hard-s0")                 # a name from ``python -m trainers.policy list``
    env = ShieldWrapper(gym.make("shieldpis/Merge-v0", config=policy.env_config), "sem")
    obs, info = env.reset(seed=0)
    while True:
        obs, reward, terminated, truncated, info = env.step(policy(obs, info))
        if terminated or truncated:
            break

A policy is a folder ``policies/<name>/`` with ``actor.pt`` (the actor's weights, float32, nothing else) and
``policy.json`` (what rebuilds it: the observation layout, the hidden widths, and what it was trained on).
The policy reads everything it needs from ``obs`` and ``info`` of ``reset`` and ``step``: the CAVs'
kinematics observations, ``info["action_mask"]``, and for a policy that observes shared intents (MAPPO-PIS)
``info["agents_positions"]`` and the intents the CAVs shared at the last decision, ``info["shield"]["intents"]``
(the final trajectories of the shield's last correction; :class:`shieldpis.wrappers.ShieldWrapper` puts them
there, and ``ShieldWrapper(env, "none")`` gives the IGM's intents without correcting anything). At the first
decision of an episode (``reset``) there are no intents yet, as in training.

    python -m trainers.policy list              # the shipped policies, one line each
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
POLICY_DIR = ROOT / "policies"
ACTOR_FILE, META_FILE = "actor.pt", "policy.json"


def export_policy(run: str | Path, dest: str | Path, **extra) -> Path:
    """Write the final actor of ``run`` (its last checkpoint) and its rebuild config to ``dest``."""
    from trainers.train import env_spec, load_checkpoint, load_run_config

    cfg = load_run_config(run).resolved()
    spec = env_spec(cfg)
    state = load_checkpoint(run)
    dest = Path(dest)
    dest.mkdir(parents=True, exist_ok=True)
    actor = {k: v.detach().to(torch.float32).clone() for k, v in state["learner"]["actor"].items()}
    torch.save(actor, dest / ACTOR_FILE)
    counters = state.get("counters", {})
    meta = {"schema": "shieldpis.policy/1", "algo": cfg.algo, "mode": cfg.mode, "traffic": cfg.traffic,
            "seed": cfg.seed, "shield": cfg.shield, "intents": bool(cfg.intents), "agent_id": cfg.agent_id,
            "n_slots": spec.n_slots, "hidden": list(cfg.hidden), "obs_dim": spec.obs_dim,
            "env_steps": counters.get("global_step"), "init_from": cfg.init_from, **extra}
    (dest / META_FILE).write_text(json.dumps(meta, indent=1))
    return dest


class Policy:
    """A shipped actor on the reference env: ``policy(obs, info) -> tuple of action codes`` (one per CAV).

    ``deterministic`` (default) takes the most probable available action; otherwise actions are sampled
    from the actor's distribution with the policy's own generator (``seed``)."""

    def __init__(self, name: str, actor, meta: dict, deterministic: bool = True, seed: int = 0) -> None:
        from trainers.rollouts import EnvSpec

        self.name, self.actor, self.meta = name, actor, meta
        self.deterministic = deterministic
        self.rng = np.random.default_rng(seed)
        self.spec = EnvSpec(mode=meta["mode"], traffic=meta["traffic"], intents=meta["intents"],
                            agent_id=meta["agent_id"], n_slots=meta["n_slots"], hidden=tuple(meta["hidden"]))

    @property
    def env_config(self) -> dict:
        """The reference env's config of the scenario this policy was trained on."""
        return {"mode": self.meta["mode"], "traffic": self.meta["traffic"]}

    def __repr__(self) -> str:
        return f"Policy({self.name!r}, {self.meta['algo']}, {self.meta['mode']}/{self.meta['traffic']})"

    def features(self, obs, info: dict) -> tuple[np.ndarray, np.ndarray]:
        """The actor's input (n_slots, obs_dim) and the action masks (n_slots, 5) from ``obs`` and ``info``."""
        from trainers.rollouts import INTENT_DIM, INTENT_NEIGHBOURS, INTENT_SAMPLES, INTENT_SCALE, KIN_DIM

        s = self.spec
        obs = list(obs) if isinstance(obs, (tuple, list)) else [obs]
        n = len(obs)
        if n > s.n_slots:
            raise ValueError(f"obs: {n} CAVs, but the policy has {s.n_slots} slots")
        kin = np.zeros((s.n_slots, KIN_DIM), np.float32)
        kin[:n] = np.stack([np.asarray(o, np.float32).reshape(-1) for o in obs])
        parts = [kin]
        if s.agent_id:
            parts.append(np.eye(s.n_slots, dtype=np.float32))
        if s.intents:
            feats = np.zeros((s.n_slots, INTENT_DIM), np.float32)
            shared = (info.get("shield") or {}).get("intents")
            if shared is not None and n >= 2:
                if "agents_positions" not in info:
                    raise ValueError("info: agents_positions missing (the policy observes shared intents; play it "
                                     "on shieldpis/Merge-v0)")
                pos = np.asarray(info["agents_positions"], np.float64).reshape(n, 2)
                traj = np.asarray(shared, np.float64)  # (n, samples, 2)
                if traj.shape[:1] != (n,):
                    raise ValueError(f"info: shield intents for {traj.shape[0]} CAVs, obs has {n}")
                xy = traj[:, [min(k, traj.shape[1] - 1) for k in INTENT_SAMPLES], :2]
                dist = np.linalg.norm(pos[:, None] - pos[None], axis=-1)
                np.fill_diagonal(dist, np.inf)
                w = 1 + 2 * len(INTENT_SAMPLES)
                for i in range(n):
                    for m, j in enumerate(np.argsort(dist[i], kind="stable")[: min(INTENT_NEIGHBOURS, n - 1)]):
                        feats[i, m * w] = 1.0
                        feats[i, m * w + 1: (m + 1) * w] = ((xy[j] - pos[i]) / np.array(INTENT_SCALE)).reshape(-1)
            parts.append(feats)
        avail = np.ones((s.n_slots, 5), np.float32)
        if "action_mask" in info:
            avail[:n] = np.asarray(info["action_mask"], np.float32).reshape(n, 5)
        return np.concatenate(parts, axis=1), avail

    @torch.no_grad()
    def __call__(self, obs, info: dict) -> tuple[int, ...]:
        from trainers.nets import sample_masked

        x, avail = self.features(obs, info)
        n = len(obs) if isinstance(obs, (tuple, list)) else 1
        logits = self.actor(torch.from_numpy(x), torch.from_numpy(avail)).numpy()[:n]
        if self.deterministic:
            return tuple(int(a) for a in logits.argmax(axis=-1))
        return tuple(int(a) for a in sample_masked(logits, self.rng)[0])


def _folder(name: str, root: Path | None = None) -> Path:
    root = Path(root) if root is not None else POLICY_DIR
    path = Path(name)
    if (path / META_FILE).is_file():
        return path
    path = root / name
    if not (path / META_FILE).is_file():
        known = ", ".join(available(root)) or "none"
        raise ValueError(f"policy: no shipped policy named {name!r} (shipped: {known})")
    return path


def load(name: str, deterministic: bool = True, seed: int = 0, root: str | Path | None = None) -> Policy:
    """The shipped policy ``name`` (or a policy folder's path) as a :class:`Policy`."""
    from trainers.nets import Actor

    folder = _folder(name, root)
    meta = json.loads((folder / META_FILE).read_text())
    actor = Actor(meta["obs_dim"], tuple(meta["hidden"]))
    actor.load_state_dict(torch.load(folder / ACTOR_FILE, map_location="cpu", weights_only=True))
    actor.eval()
    return Policy(folder.name, actor, meta, deterministic=deterministic, seed=seed)


def available(root: str | Path | None = None) -> list[str]:
    root = Path(root) if root is not None else POLICY_DIR
    return sorted(p.parent.name for p in root.glob(f"*/{META_FILE}")) if root.is_dir() else []


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] != ["list"] or len(argv) > 1:
        sys.stderr.write("usage: python -m trainers.policy list\n")
        return 2
    names = available()
    if not names:
        print("no shipped policies in policies/")
    for name in names:
        m = json.loads((POLICY_DIR / name / META_FILE).read_text())
        steps = f"{m['env_steps']:,d}" if m.get("env_steps") else "?"
        print(f"{name:34s} {m['algo']:10s} {m['mode']:5s} {m['traffic']:13s} seed {m['seed']:<5d} shield "
              f"{m['shield']:5s} intents {str(m['intents']).lower():5s} {steps} steps")
    return 0


__all__ = ["Policy", "available", "export_policy", "load"]

if __name__ == "__main__":
    raise SystemExit(main())
