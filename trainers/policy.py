"""Shipped policies with the torch actor they were trained as; export of a run's final actor.

    from trainers.policy import load
    policy = load("t1-mappo-pis-hard-s0")        # policy(obs, info) -> actions, as shieldpis.policy.load
    python -m trainers.policy list              # the shipped policies, one line each

The folder format, the input layout and how a policy reads shared intents from ``info`` are
:mod:`shieldpis.policy`'s; this module adds the torch forward pass (``trainers.nets.Actor``, bit for bit the
trained network) and :func:`export_policy`, which ``trainers.reproduce`` calls when a run is done.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import torch

from shieldpis import policy as _np_policy
from shieldpis.policy import ACTOR_FILE, META_FILE, SCHEMA, available, policy_dir


def export_policy(run: str | Path, dest: str | Path, **extra) -> Path:
    """Write the final actor of ``run`` (its last checkpoint, weights only) and its rebuild config to ``dest``."""
    from trainers.train import env_spec, load_checkpoint, load_run_config

    cfg = load_run_config(run).resolved()
    spec = env_spec(cfg)
    state = load_checkpoint(run)
    dest = Path(dest)
    dest.mkdir(parents=True, exist_ok=True)
    weights = {k: v.detach().cpu().numpy().astype(np.float32) for k, v in state["learner"]["actor"].items()}
    np.savez(dest / ACTOR_FILE, **weights)
    counters = state.get("counters", {})
    meta = {"schema": SCHEMA, "algo": cfg.algo, "mode": cfg.mode, "traffic": cfg.traffic, "seed": cfg.seed,
            "shield": cfg.shield, "intents": bool(cfg.intents), "agent_id": cfg.agent_id, "n_slots": spec.n_slots,
            "hidden": list(cfg.hidden), "obs_dim": spec.obs_dim, "env_steps": counters.get("global_step"),
            "init_from": cfg.init_from, "safety_distance": cfg.safety_distance, **extra}
    (dest / META_FILE).write_text(json.dumps(meta, indent=1))
    return dest


class TorchPolicy(_np_policy.Policy):
    """:class:`shieldpis.policy.Policy` with the trained torch actor's forward pass."""

    def __init__(self, name, weights, meta, deterministic=True, seed=0) -> None:
        from trainers.nets import Actor

        super().__init__(name, weights, meta, deterministic, seed)
        self.actor = Actor(int(meta["obs_dim"]), tuple(meta["hidden"]))
        self.actor.load_state_dict({k: torch.from_numpy(v) for k, v in weights.items()})
        self.actor.eval()

    @torch.no_grad()
    def logits(self, x, avail):
        return self.actor(torch.as_tensor(np.asarray(x, np.float32)), torch.as_tensor(np.asarray(avail, np.float32))
                          ).numpy()


def load(name: str | Path, deterministic: bool = True, seed: int = 0, root: str | Path | None = None) -> TorchPolicy:
    """The shipped policy ``name`` (or a policy folder) with its torch actor."""
    pname, weights, meta = _np_policy.read(name, root)
    return TorchPolicy(pname, weights, meta, deterministic=deterministic, seed=seed)


def listing(root: str | Path | None = None) -> list[str]:
    base = Path(root) if root is not None else policy_dir()
    lines = []
    for name in available(base):
        m = json.loads((base / name / META_FILE).read_text())
        steps = f"{m['env_steps']:,d}" if m.get("env_steps") else "?"
        lines.append(f"{name:34s} {m['algo']:10s} {m['mode']:5s} {m['traffic']:13s} seed {m['seed']:<5d} "
                     f"shield {m['shield']:5s} intents {str(m['intents']).lower():5s} {steps:>10s} steps")
    return lines


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv != ["list"]:
        sys.stderr.write("usage: python -m trainers.policy list\n")
        return 2
    lines = listing()
    print("\n".join(lines) if lines else f"no shipped policies in {policy_dir()}")
    return 0


__all__ = ["TorchPolicy", "export_policy", "listing", "load"]

if __name__ == "__main__":
    raise SystemExit(main())
