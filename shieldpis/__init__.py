"""shieldpis: formal safety shields for multi-agent driving policies."""

from gymnasium.envs.registration import register, registry

from shieldpis._validate import SceneError
from shieldpis.road import Road
from shieldpis.scene import Scene
from shieldpis.shields import Shield, ShieldResult, make_shield, register_shield

__version__ = "0.1.0"
__all__ = ["Road", "Scene", "SceneError", "ENV_ID", "FAST_ENV_ID", "Shield", "ShieldResult", "make_shield",
           "register_shield"]

ENV_ID = "shieldpis/Merge-v0"
if ENV_ID not in registry:
    register(id=ENV_ID, entry_point="shieldpis.envs.highway_merge:PaperMergeEnv")

FAST_ENV_ID = "shieldpis/FastMerge-v0"  # gymnasium.make_vec(FAST_ENV_ID, num_envs=E, config={...}): the batched sim
if FAST_ENV_ID not in registry:
    register(id=FAST_ENV_ID, vector_entry_point="shieldpis.envs.fast_merge:FastMergeEnv")
