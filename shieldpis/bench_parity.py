"""Parity of the fast simulator with the reference env: the same seeds and actions, episode by episode.

Episode k has seed ``seed + k`` and random actions drawn from ``numpy.random.default_rng(seed + k)`` (one
code 0-4 per CAV slot per decision); it runs until it terminates or is truncated (at most ``steps``
decisions). The reference env (``shieldpis/Merge-v0``, highway-env) plays the episodes one after the other;
the fast simulator plays all of them as one batch. At every decision both must give exactly (==, not a
tolerance) the same observation, reward, per-agent rewards, termination, truncation, crashes, action mask
and mean reward terms; the first mismatch of an episode is recorded with what differed.

:func:`run_shielded_parity` does the same with a shield: the reference env inside ``ShieldWrapper`` and the
fast simulator with the same shield, each episode on its own (one scene, a shield seeded with the episode's
seed on both sides, so that both draw the same tie noise), comparing also the shield's executed actions,
interventions and certificates at every decision.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

QUANTITIES = ("obs", "reward", "terminated", "truncated", "agents_rewards", "agents_crashed", "action_mask",
              "reward_terms", "shield")
SHIELD_KEYS = ("executed", "intervened", "certified")


@dataclass
class Divergence:
    episode: int
    seed: int
    step: int
    quantities: list[str]
    max_obs_error: float

    def line(self) -> str:
        return (f"episode {self.episode} (seed {self.seed}): first differs at decision {self.step} in "
                f"{', '.join(self.quantities)} (largest observation difference {self.max_obs_error:.3g})")


@dataclass
class ParityReport:
    mode: str
    traffic: str
    episodes: int
    steps: int
    decisions: int = 0  # decisions compared, all episodes
    crashes: int = 0  # episodes that ended in a crash
    divergent: list[Divergence] = field(default_factory=list)
    shield: str | None = None  # run_shielded_parity: the shield's name
    interventions: int = 0  # run_shielded_parity: CAV decisions the shield changed, all episodes

    @property
    def identical_fraction(self) -> float:
        return 1.0 - len(self.divergent) / max(self.episodes, 1)

    def to_dict(self) -> dict:
        return {"mode": self.mode, "traffic": self.traffic, "episodes": self.episodes, "steps": self.steps,
                "decisions": self.decisions, "crashed_episodes": self.crashes,
                "identical": self.episodes - len(self.divergent), "identical_fraction": self.identical_fraction,
                "divergent": [d.line() for d in self.divergent], "shield": self.shield,
                "interventions": self.interventions}


def _reference_episode(cfg: dict, seed: int, actions: np.ndarray):
    """Per decision (0: the reset): (obs, reward, terminated, truncated, info) of the reference env."""
    import gymnasium as gym

    from shieldpis import ENV_ID

    env = gym.make(ENV_ID, config=cfg).unwrapped
    obs, info = env.reset(seed=seed)
    out = [(np.stack(obs), None, False, False, info)]
    for t in range(actions.shape[0]):
        n = len(env.controlled_vehicles)
        obs, reward, terminated, truncated, info = env.step(tuple(int(a) for a in actions[t, :n]))
        out.append((np.stack(obs), reward, terminated, truncated, info))
        if terminated or truncated:
            break
    env.close()
    return out


def run_parity(mode: str = "hard", traffic: str = "homogeneous", episodes: int = 20, seed: int = 0,
               steps: int = 100, progress=None, config: dict | None = None) -> ParityReport:
    """Compare ``episodes`` episodes of the reference env and the fast simulator (module docstring);
    ``config``: further reference-env keys for both (e.g. ``{"reward": "paper"}``)."""
    from shieldpis.envs.fast_merge import FastMergeEnv

    cfg = {**(config or {}), "mode": mode, "traffic": traffic, "duration": steps}
    fast = FastMergeEnv(episodes, config=cfg)
    c = fast.max_cavs
    actions = np.stack([np.random.default_rng(seed + k).integers(0, 5, size=(steps, c)) for k in range(episodes)],
                       axis=1)  # (steps, E, C)
    obs, info = fast.reset(seed=seed)
    report = ParityReport(mode, traffic, episodes, steps)
    fast_steps = [{k: (obs[k], None, False, False, {name: _row(value, k) for name, value in info.items()})
                   for k in range(episodes)}]
    live = np.ones(episodes, dtype=bool)
    for t in range(steps):
        obs, reward, terminated, truncated, info = fast.step(actions[t])
        ended = terminated | truncated
        record = {}
        for k in np.flatnonzero(live):
            final = bool(ended[k])
            src = info["final_info"] if final else info
            record[k] = (info["final_obs"][k] if final else obs[k], reward[k], bool(terminated[k]),
                         bool(truncated[k]), {name: _row(value, k) for name, value in src.items()})
        fast_steps.append(record)
        live &= ~ended
        if not live.any():
            break
    for k in range(episodes):
        ref = _reference_episode(cfg, seed + k, actions[:, k])
        for t, (r_obs, r_reward, r_term, r_trunc, r_info) in enumerate(ref):
            f_obs = fast_steps[t][k][0]
            n = r_obs.shape[0]
            checks = _compare((r_obs, r_reward, r_term, r_trunc, r_info), fast_steps[t][k], False)
            report.decisions += t > 0
            if not all(checks.values()):
                error = float(np.abs(r_obs - f_obs[:n]).max()) if r_obs.shape == f_obs[:n].shape else float("inf")
                report.divergent.append(Divergence(k, seed + k, t, [q for q in QUANTITIES if not checks.get(q, True)],
                                                   error))
                break
        if len(ref) > 1 and ref[-1][2]:
            report.crashes += 1
        if progress is not None:
            progress(k)
    return report


def _compare(r_step, f_step, shield: bool) -> dict:
    """Which quantities of one decision agree (reference step, fast step; the fast arrays of one scene)."""
    r_obs, r_reward, r_term, r_trunc, r_info = r_step
    f_obs, f_reward, f_term, f_trunc, f_info = f_step
    n = r_obs.shape[0]
    checks = {
        "obs": np.array_equal(r_obs, f_obs[:n]),
        "reward": r_reward == f_reward,  # None == None at the reset
        "terminated": r_term == f_term,
        "truncated": r_trunc == f_trunc,
        "agents_rewards": np.array_equal(np.asarray(r_info["agents_rewards"]), f_info["agents_rewards"][:n]),
        "agents_crashed": np.array_equal(np.asarray(r_info["agents_crashed"]), f_info["agents_crashed"][:n]),
        "action_mask": np.array_equal(r_info["action_mask"], f_info["action_mask"][:n]),
        "reward_terms": all(r_info["rewards"][q] == f_info["rewards"][q] for q in r_info["rewards"]),
    }
    if shield and r_reward is not None:  # (no shield decision at the reset)
        checks["shield"] = all(tuple(f_info["shield"][key][:n]) == tuple(r_info["shield"][key]) for key in SHIELD_KEYS)
    return checks


def run_shielded_parity(mode: str = "hard", traffic: str = "homogeneous", episodes: int = 20, seed: int = 0,
                        steps: int = 100, shield: str = "sem", progress=None) -> ParityReport:
    """Compare ``episodes`` shielded episodes (module docstring): episode k the reference env in ShieldWrapper
    and the fast simulator (E = 1), both with ``make_shield(shield, seed=seed + k)``, the seeds and actions of
    :func:`run_parity`."""
    import gymnasium as gym

    from shieldpis import ENV_ID, make_shield
    from shieldpis.envs.fast_merge import FastMergeEnv
    from shieldpis.wrappers import ShieldWrapper

    cfg = {"mode": mode, "traffic": traffic, "duration": steps}
    report = ParityReport(mode, traffic, episodes, steps, shield=shield)
    for k in range(episodes):
        s = seed + k
        fast = FastMergeEnv(1, config=cfg, shield=make_shield(shield, seed=s))
        ref = ShieldWrapper(gym.make(ENV_ID, config=cfg), make_shield(shield, seed=s))
        actions = np.random.default_rng(s).integers(0, 5, size=(steps, fast.max_cavs))
        f_obs, f_info = fast.reset(seed=s)
        r_obs, r_info = ref.reset(seed=s)
        r_step = (np.stack(r_obs), None, False, False, r_info)
        f_step = (f_obs[0], None, False, False, _row(f_info, 0))
        for t in range(steps + 1):
            checks = _compare(r_step, f_step, True)
            report.decisions += t > 0
            if not all(checks.values()):
                r_o, f_o = r_step[0], f_step[0][: r_step[0].shape[0]]
                error = float(np.abs(r_o - f_o).max()) if r_o.shape == f_o.shape else float("inf")
                report.divergent.append(Divergence(k, s, t, [q for q in QUANTITIES if not checks.get(q, True)], error))
                break
            if t > 0:
                report.interventions += int(np.sum(r_step[4]["shield"]["intervened"]))
            if t == steps or r_step[2] or r_step[3]:
                report.crashes += bool(r_step[2])
                break
            n = len(ref.unwrapped.controlled_vehicles)
            r_obs, r_reward, r_term, r_trunc, r_info = ref.step(tuple(int(a) for a in actions[t, :n]))
            obs, reward, terminated, truncated, info = fast.step(actions[t][None])
            ended = bool(terminated[0] or truncated[0])
            src = info["final_info"] if ended else info
            r_step = (np.stack(r_obs), r_reward, r_term, r_trunc, r_info)
            f_step = (info["final_obs"][0] if ended else obs[0], reward[0], bool(terminated[0]), bool(truncated[0]),
                      {**_row({key: value for key, value in src.items() if key != "shield"}, 0),
                       "shield": {key: info["shield"][key][0] for key in SHIELD_KEYS}})
        ref.close()
        fast.close()
        if progress is not None:
            progress(k)
    return report


def _row(value, k):
    if isinstance(value, dict):
        return {name: _row(v, k) for name, v in value.items()}
    return value[k]


__all__ = ["Divergence", "ParityReport", "run_parity", "run_shielded_parity"]
