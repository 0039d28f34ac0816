"""Run the paper's merge scenario for a few decisions and save the state as a scene file."""

import gymnasium as gym
import numpy as np

import shieldpis
from shieldpis import Scene

env = gym.make(shieldpis.ENV_ID, config={"mode": "hard", "traffic": "heterogeneous"})
obs, info = env.reset(seed=3)
rng = np.random.default_rng(0)
for _ in range(10):
    action = tuple(int(rng.choice(np.flatnonzero(mask))) for mask in info["action_mask"])
    obs, reward, terminated, truncated, info = env.step(action)
scene = Scene.from_highway_env(env)  # every vehicle as arrays, ready for a shield
scene.to_json("scene.json")  # then: shieldpis validate scene.json
print(scene, "mean CAV speed", round(info["average_speed"], 2))
