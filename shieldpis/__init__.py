"""shieldpis: formal safety shields for multi-agent driving policies."""

from gymnasium.envs.registration import register, registry

from shieldpis._validate import SceneError
from shieldpis.road import Road
from shieldpis.scene import Scene
from shieldpis.shields import Shield, ShieldResult, make_shield, register_shield

__version__ = "0.1.0"
__all__ = ["Road", "Scene", "SceneError", "ENV_ID", "Shield", "ShieldResult", "make_shield", "register_shield"]

ENV_ID = "shieldpis/Merge-v0"
if ENV_ID not in registry:
    register(id=ENV_ID, entry_point="shieldpis.envs.highway_merge:PaperMergeEnv")
