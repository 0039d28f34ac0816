"""Train MAPPO, MAPPO-PIS, MAA2C or MAACKTR on the paper's merge scenario.

    python -m trainers.train --algo mappo-pis --shield sem --mode easy --seed 0 --steps 2000000 --out runs/pis
    python -m trainers.train --algo mappo-pis --mode hard --init-from runs/pis --out runs/pis-hard   # curriculum
    python -m trainers.train --out runs/pis --resume                      # continue an interrupted run
    python -m trainers.train --algo mappo --ray --ray-workers 2 ...       # rollouts on Ray actors

The loop, top to bottom: collect a batch (``n_envs * n_steps`` decisions) with the current actor, update
(:class:`trainers.algos.Learner`), log to TensorBoard, checkpoint. A checkpoint holds everything needed to
continue exactly as if uninterrupted: networks, optimisers, value normaliser, counters, the RNG states of
torch / numpy / python and every env with its shield and sampling generator.
"""

from __future__ import annotations

import dataclasses
import json
import os
import random
import sys
import time
from pathlib import Path

import numpy as np
import torch

from trainers.algos import Learner
from trainers.config import TrainConfig, parse_args
from trainers.rollouts import EnvSpec, make_rollouts

CHECKPOINT_DIR = "checkpoints"
CURVE_FILE = "curve.jsonl"  # one line per periodic evaluation
METRICS_FILE = "metrics.jsonl"  # one line per update: the training episodes' statistics
EVAL_SEED = 1_000_000  # the periodic evaluations' episodes: seeds EVAL_SEED + i (disjoint from test seeds)


def env_spec(cfg: TrainConfig) -> EnvSpec:
    shield_config = {"safety_distance": cfg.safety_distance} if cfg.safety_distance else {}
    return EnvSpec(seed=cfg.seed, mode=cfg.mode, traffic=cfg.traffic, shield=cfg.shield, intents=cfg.intents,
                   agent_id=cfg.agent_id, reward=cfg.reward, reward_scale=cfg.reward_scale,
                   intervention_penalty=cfg.intervention_penalty, hidden=tuple(cfg.hidden), sim=cfg.sim,
                   shield_config=shield_config)


def checkpoints(run: str | Path) -> list[Path]:
    """The run's checkpoints, oldest first."""
    d = Path(run) / CHECKPOINT_DIR
    return sorted(d.glob("ckpt_*.pt")) if d.is_dir() else []


def load_run_config(run: str | Path) -> TrainConfig:
    path = Path(run) / "config.json"
    if not path.is_file():
        raise ValueError(f"run: no config.json in {run}")
    return TrainConfig.from_dict(json.loads(path.read_text()))


LEARNER_FILE = "learner.pt"  # a finished run's learner state alone (what a curriculum run starts from)


def load_checkpoint(run: str | Path) -> dict:
    """The run's last checkpoint; for a results folder without checkpoints, its ``learner.pt``."""
    found = checkpoints(run)
    if not found and (Path(run) / LEARNER_FILE).is_file():
        return torch.load(Path(run) / LEARNER_FILE, map_location="cpu", weights_only=False)
    if not found:
        raise ValueError(f"run: no checkpoint in {Path(run) / CHECKPOINT_DIR}")
    return torch.load(found[-1], map_location="cpu", weights_only=False)


class Trainer:
    """One run: ``Trainer(cfg).run()``. ``cfg`` is resolved and validated here."""

    def __init__(self, cfg: TrainConfig) -> None:
        cfg = cfg.resolved()
        self.cfg = cfg
        self.out = Path(cfg.out)
        torch.set_num_threads(cfg.torch_threads)
        self.spec = env_spec(cfg)
        self.global_step, self.update_idx, self.episodes = 0, 0, 0
        resume_state = None
        if cfg.resume:
            resume_state = load_checkpoint(self.out)
        self._seed_everything(cfg.seed)
        self.learner = Learner(cfg, self.spec.obs_dim, self.spec.share_dim)
        if cfg.init_from:
            self._init_from(cfg.init_from)
        self.rollouts = make_rollouts(self.spec, cfg.n_envs, cfg.ray, cfg.ray_workers, cfg.ray_address)
        if resume_state is not None:
            self._restore(resume_state)
        self.out.mkdir(parents=True, exist_ok=True)
        for name in (CURVE_FILE, METRICS_FILE):  # lines past the checkpoint are redone on resume
            _truncate_jsonl(self.out / name, self.global_step)
        (self.out / "config.json").write_text(dataclasses.replace(cfg, resume=False).to_json())
        self.writer = None

    # ------------------------------------------------------------------ seeding and state

    @staticmethod
    def _seed_everything(seed: int) -> None:
        random.seed(seed)
        np.random.seed(seed % 2 ** 32)
        torch.manual_seed(seed)

    def _init_from(self, run: str) -> None:
        src_cfg = load_run_config(run).resolved()
        src = env_spec(src_cfg)
        if (src.obs_dim, src.share_dim) != (self.spec.obs_dim, self.spec.share_dim):
            raise ValueError(f"init_from: {run} has observation sizes {(src.obs_dim, src.share_dim)}, this run "
                             f"{(self.spec.obs_dim, self.spec.share_dim)} (intents / agent_id must match)")
        if list(src_cfg.hidden) != list(self.cfg.hidden):
            raise ValueError(f"init_from: {run} has hidden {src_cfg.hidden}, this run {self.cfg.hidden}")
        state = load_checkpoint(run)
        self.learner.load_state_dict(state["learner"])

    def state_dict(self) -> dict:
        return {
            "config": json.loads(self.cfg.to_json()),
            "learner": self.learner.state_dict(),
            "counters": {"global_step": self.global_step, "update": self.update_idx, "episodes": self.episodes},
            "rng": {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state()},
            "envs": self.rollouts.get_state(),
        }

    def _restore(self, state: dict) -> None:
        self.learner.load_state_dict(state["learner"])
        c = state["counters"]
        self.global_step, self.update_idx, self.episodes = c["global_step"], c["update"], c["episodes"]
        random.setstate(state["rng"]["python"])
        np.random.set_state(state["rng"]["numpy"])
        torch.set_rng_state(state["rng"]["torch"])
        self.rollouts.set_state(state["envs"])

    def save(self) -> Path:
        d = self.out / CHECKPOINT_DIR
        d.mkdir(parents=True, exist_ok=True)
        path = d / f"ckpt_{self.update_idx:07d}.pt"
        tmp = path.with_suffix(".tmp")
        torch.save(self.state_dict(), tmp)
        os.replace(tmp, path)
        for old in checkpoints(self.out)[: -self.cfg.keep_checkpoints]:
            old.unlink()
        return path

    # ------------------------------------------------------------------ loop

    def run(self) -> list[dict]:
        """Train until ``cfg.steps``; returns one metrics dict per update of this call."""
        from torch.utils.tensorboard import SummaryWriter

        cfg = self.cfg
        per_update = cfg.n_envs * cfg.n_steps
        self.writer = SummaryWriter(str(self.out / "tb"), purge_step=self.global_step or None)
        if self.update_idx == 0:
            self.writer.add_text("config", "\n".join(f"    {line}" for line in cfg.to_json().splitlines()))
        bar = None
        if cfg.progress:
            from tqdm import tqdm
            bar = tqdm(total=cfg.steps, initial=min(self.global_step, cfg.steps), unit="step", dynamic_ncols=True)
        history = []
        try:
            while self.global_step < cfg.steps:
                t0 = time.perf_counter()
                batch = self.rollouts.collect(self.learner.actor.state_dict(), cfg.n_steps)
                t1 = time.perf_counter()
                metrics = self.learner.update(batch)
                t2 = time.perf_counter()
                self.global_step += per_update
                self.update_idx += 1
                self.episodes += len(batch["episodes"])
                metrics.update(self._batch_metrics(batch))
                metrics.update({"fps": per_update / (t2 - t0), "rollout_fps": per_update / (t1 - t0),
                                "update_s": t2 - t1, "global_step": self.global_step, "episodes": self.episodes})
                self._log(metrics)
                _append_jsonl(self.out / METRICS_FILE, {k: metrics[k] for k in _METRIC_KEYS if k in metrics})
                if cfg.eval_every and self.episodes // cfg.eval_every > (self.episodes - len(batch["episodes"])) \
                        // cfg.eval_every:
                    metrics.update(self.periodic_eval())
                history.append(metrics)
                if bar is not None:
                    bar.update(min(per_update, cfg.steps - bar.n))
                    if "episode_reward" in metrics:
                        bar.set_postfix(reward=f"{metrics['episode_reward']:.1f}", fps=f"{metrics['fps']:.0f}")
                if self.update_idx % cfg.checkpoint_every == 0 or self.global_step >= cfg.steps:
                    self.save()
        finally:
            if bar is not None:
                bar.close()
            self.writer.close()
        return history

    def periodic_eval(self) -> dict:
        """The deterministic policy on ``eval_episodes`` fixed seeded episodes of the fast simulator (the run's
        shield and intents); one line appended to ``curve.jsonl``, logged under ``eval/``."""
        from trainers.rollouts import FastWorker

        cfg = self.cfg
        # a fresh worker each time (its shield's tie noise from its seed), so a resumed run evaluates alike
        evaluator = FastWorker(dataclasses.replace(self.spec, sim="fast"), list(range(cfg.eval_episodes)))
        seeds = [EVAL_SEED + i for i in range(cfg.eval_episodes)]
        eps = evaluator.play(self.learner.actor.state_dict(), seeds)
        row = {"global_step": self.global_step, "episodes": self.episodes,
               "reward": float(np.mean([e["reward"] for e in eps])),
               "reward_std": float(np.std([e["reward"] for e in eps])),
               "crash_episodes": float(np.mean([e["crashed"] for e in eps])),
               "speed": float(np.mean([e["speed"] for e in eps])),
               "length": float(np.mean([e["length"] for e in eps])),
               "intervention_rate": float(sum(e["interventions"] for e in eps) / max(1, sum(e["decisions"]
                                                                                          for e in eps)))}
        _append_jsonl(self.out / CURVE_FILE, row)
        for k in ("reward", "crash_episodes", "speed", "intervention_rate"):
            self.writer.add_scalar(f"eval/{k}", row[k], self.global_step)
        return {f"eval_{k}": v for k, v in row.items() if k not in ("global_step", "episodes")}

    @staticmethod
    def _batch_metrics(b: dict) -> dict:
        act = b["active"] > 0
        out = {"intervention_rate": float(b["intervened"][act].mean()),
               "uncertified_rate": float(b["uncertified"][act].mean()),
               "step_reward": float(b["rewards"][act].mean())}
        eps = b["episodes"]
        if eps:
            out.update({
                "episode_reward": float(np.mean([e["reward"] for e in eps])),
                "episode_length": float(np.mean([e["length"] for e in eps])),
                "collision_rate": float(np.mean([e["crashed"] for e in eps])),
                "speed": float(np.mean([e["speed"] for e in eps])),
                "n_episodes": len(eps),
            })
        return out

    def _log(self, m: dict) -> None:
        groups = {"losses": ("policy_loss", "value_loss", "entropy", "approx_kl", "clipfrac", "explained_variance",
                             "value_mean"),
                  "charts": ("fps", "rollout_fps", "update_s", "episode_reward", "episode_length", "collision_rate",
                             "speed", "step_reward", "episodes"),
                  "shield": ("intervention_rate", "uncertified_rate")}
        for group, keys in groups.items():
            for k in keys:
                if k in m and np.isfinite(m[k]):
                    self.writer.add_scalar(f"{group}/{k}", m[k], self.global_step)

    def close(self) -> None:
        self.rollouts.close()


_METRIC_KEYS = ("global_step", "episodes", "episode_reward", "collision_rate", "speed", "episode_length",
                "intervention_rate", "uncertified_rate", "fps", "approx_kl", "entropy", "explained_variance")


def _append_jsonl(path: Path, row: dict) -> None:
    with open(path, "a") as f:
        f.write(json.dumps(row) + "\n")


def _truncate_jsonl(path: Path, global_step: int) -> None:
    """Keep the lines of ``path`` up to ``global_step`` (a resumed run redoes the updates after its checkpoint)."""
    if not path.is_file():
        return
    keep = [line for line in path.read_text().splitlines()
            if line.strip() and json.loads(line)["global_step"] <= global_step]
    path.write_text("".join(line + "\n" for line in keep))


def read_jsonl(path: str | Path) -> list[dict]:
    path = Path(path)
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()] if path.is_file() else []


def main(argv: list[str] | None = None) -> int:
    try:
        cfg, given = parse_args(argv)
        if cfg.resume:
            saved = load_run_config(cfg.out)
            keep = {"steps", "progress", "ray", "ray_workers", "ray_address", "torch_threads"}
            for name in given - keep - {"resume", "out"}:
                if getattr(saved, name) != getattr(cfg, name):
                    raise ValueError(f"{name}: a resumed run keeps its config (only {sorted(keep)} may change)")
            for name in keep & given:
                setattr(saved, name, getattr(cfg, name))
            saved.resume = True
            cfg = saved
        trainer = Trainer(cfg)
    except ValueError as err:
        sys.stderr.write(f"train: error: {err}\n")
        return 2
    try:
        history = trainer.run()
    finally:
        trainer.close()
    if history:
        last = history[-1]
        print(json.dumps({k: last[k] for k in ("global_step", "episode_reward", "collision_rate", "fps")
                          if k in last}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
