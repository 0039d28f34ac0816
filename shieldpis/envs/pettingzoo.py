"""PettingZoo ``ParallelEnv`` view of :class:`~shieldpis.envs.highway_merge.PaperMergeEnv`.

Agents are named ``cav0 ... cav{K-1}`` after the CAVs' order in the road (main line first, then ramp),
where K is the largest CAV count the configured episodes can have (``max_cavs``: 3 easy, 6 hard, or config
``n_cavs``); an episode with n CAVs has the agents ``cav0 ... cav{n-1}``. All agents end together: when the
episode terminates (any CAV crashed) or is truncated, every live agent gets ``terminations`` (resp.
``truncations``) True and ``agents`` empties.
"""

from __future__ import annotations

import numbers
from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from shieldpis.envs.highway_merge import PaperMergeEnv


class PaperMergeParallelEnv(ParallelEnv):
    """
    Parallel multi-agent API over a :class:`PaperMergeEnv`.

    ``rewards[agent]`` is that CAV's own r_i (``info["agents_rewards"]``), not the env's mean reward; each
    agent's info holds its ``action_mask`` (int8, shape (5,)), ``speed`` and ``crashed``. Missing actions
    default to IDLE.
    """

    metadata = {
        "name": "shieldpis_merge_v0",
        "render_modes": ["human", "rgb_array"],
        "is_parallelizable": True,
    }

    def __init__(
        self, env: PaperMergeEnv | None = None, render_mode: str | None = None, **config: Any
    ) -> None:
        """
        :param env: an existing env to wrap; if None, one is built as ``PaperMergeEnv(config, render_mode)``
        :param config: PaperMergeEnv config keys (only when ``env`` is None)
        """
        if env is None:
            env = PaperMergeEnv(config=config or None, render_mode=render_mode)
        elif config or render_mode is not None:
            raise ValueError("give either an env instance or config keys / render_mode, not both")
        self.env = env
        self.render_mode = env.render_mode
        self.possible_agents = [f"cav{i}" for i in range(env.max_cavs)]
        obs_shape = env.observation_space.spaces[0].shape
        self._observation_spaces = {
            a: spaces.Box(low=-np.inf, high=np.inf, shape=obs_shape, dtype=np.float32)
            for a in self.possible_agents
        }
        self._action_spaces = {a: spaces.Discrete(PaperMergeEnv.N_ACTIONS) for a in self.possible_agents}
        self.agents: list[str] = []

    def observation_space(self, agent: str) -> spaces.Box:
        return self._observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Discrete:
        return self._action_spaces[agent]

    def reset(self, seed: int | None = None, options: dict | None = None):
        """Reset the wrapped env (same ``seed`` and ``options`` as ``PaperMergeEnv.reset``)."""
        n_cavs, n_agents = (options or {}).get("n_cavs"), len(self.possible_agents)
        if isinstance(n_cavs, numbers.Integral) and n_cavs > n_agents:
            raise ValueError(f"options['n_cavs']={n_cavs} exceeds the {n_agents} possible agents of this env")
        obs, info = self.env.reset(seed=seed, options=options)
        if len(obs) > len(self.possible_agents):  # a config change through options["config"]
            raise ValueError(f"{len(obs)} CAVs exceed the {len(self.possible_agents)} possible agents")
        self.agents = self.possible_agents[: len(obs)]
        return self._per_agent(obs), self._agent_infos(info)

    def step(self, actions: dict[str, int]):
        """
        One decision for every live agent; agents absent from ``actions`` take IDLE (1).

        :return: observations, rewards, terminations, truncations, infos (dicts keyed by the live agents)
        """
        if not self.agents:
            return {}, {}, {}, {}, {}
        unknown = set(actions) - set(self.possible_agents)
        if unknown:
            raise ValueError(f"actions for unknown agents {sorted(unknown)}")
        joint = tuple(int(actions.get(a, PaperMergeEnv.ACTION_IDLE)) for a in self.agents)
        obs, _, terminated, truncated, info = self.env.step(joint)
        agents = self.agents
        rewards = dict(zip(agents, info["agents_rewards"], strict=True))
        terminations = dict.fromkeys(agents, bool(terminated))
        truncations = dict.fromkeys(agents, bool(truncated))
        observations = self._per_agent(obs)
        infos = self._agent_infos(info)
        if terminated or truncated:
            self.agents = []
        return observations, rewards, terminations, truncations, infos

    def _per_agent(self, values) -> dict[str, Any]:
        return dict(zip(self.possible_agents, values, strict=False))

    def _agent_infos(self, info: dict) -> dict[str, dict]:
        masks = info["action_mask"]
        return {
            a: {
                "action_mask": masks[i],
                "speed": info["agents_speeds"][i],
                "crashed": info["agents_crashed"][i],
            }
            for i, a in enumerate(self.possible_agents[: len(masks)])
        }

    def render(self):
        return self.env.render()

    def close(self) -> None:
        self.env.close()

    def state(self) -> np.ndarray:
        """All agents' observations stacked, (n_cavs, 5, 5) float32."""
        return np.stack(self.env.observation_type.observe())


def parallel_env(**config: Any) -> PaperMergeParallelEnv:
    """A new ``PaperMergeParallelEnv`` from PaperMergeEnv config keys (and ``render_mode``)."""
    return PaperMergeParallelEnv(**config)
