"""Environments: the reference merge env on highway-env, its PettingZoo view, and the batched fast simulator."""


def make_fast_merge(*args, **kwargs):
    """:func:`shieldpis.envs.fast_merge.make_fast_merge` (imported on first use)."""
    from shieldpis.envs.fast_merge import make_fast_merge as make

    return make(*args, **kwargs)


__all__ = ["make_fast_merge"]
