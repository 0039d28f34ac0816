"""The README example: drop the SEM into the reference env and watch it correct a random policy."""

import gymnasium as gym
import numpy as np

import shieldpis
from shieldpis.wrappers import ShieldWrapper

env = ShieldWrapper(gym.make(shieldpis.ENV_ID, config={"mode": "hard"}), "sem")  # drop the SEM in
obs, info = env.reset(seed=3)
rng = np.random.default_rng(0)
for _ in range(20):
    action = tuple(int(a) for a in rng.integers(0, 5, len(env.action_space)))     # any policy
    obs, reward, terminated, truncated, info = env.step(action)                    # corrected actions run
    print(info["shield"]["proposed"], "->", info["shield"]["executed"], info["shield"]["certified"])
    if terminated or truncated:
        break
