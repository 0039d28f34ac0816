"""The rollout batch and the advantage estimate shared by every algorithm.

A batch holds T decisions of E envs with N CAV slots each (padding slots inactive); arrays are numpy,
time-major: ``(T, E, N, ...)``. Per step it stores what the policy saw and did *at sampling time*:

    obs (T,E,N,Do)  share_obs (T,E,N,Ds)  avail (T,E,N,5)   the inputs and the action mask used to sample
    actions (T,E,N)  logp (T,E,N)                           the proposed action and its log-prob
    executed (T,E,N)  intervened (T,E,N)  uncertified (T,E,N)  what the shield executed and said
    rewards (T,E,N)   active (T,E,N)                        reward (incl. intervention penalty), slot in use
    terminated (T,E)  truncated (T,E)                       how the episode ended after this step
    trunc_share_obs (T,E,N,Ds)                              the final state of a truncated episode
    last_share_obs (E,N,Ds)  last_active (E,N)              the state after the last step (bootstrap)

The shield is part of the environment: the policy gradient uses the proposed action and its log-prob, so the
data are on-policy for the MDP "env o shield".
"""

from __future__ import annotations

import numpy as np

BATCH_KEYS_T = ("obs", "share_obs", "avail", "actions", "logp", "executed", "intervened", "uncertified", "rewards",
                "active", "terminated", "truncated", "trunc_share_obs")
BATCH_KEYS_LAST = ("last_share_obs", "last_active")


def concat_batches(parts: list[dict]) -> dict:
    """Concatenate per-worker batches along the env axis (axis 1 of time-major arrays, 0 of ``last_*``)."""
    out = {k: np.concatenate([p[k] for p in parts], axis=1) for k in BATCH_KEYS_T}
    out.update({k: np.concatenate([p[k] for p in parts], axis=0) for k in BATCH_KEYS_LAST})
    out["episodes"] = [e for p in parts for e in p["episodes"]]
    return out


def compute_gae(rewards: np.ndarray, values: np.ndarray, next_values: np.ndarray, terminated: np.ndarray,
                done: np.ndarray, gamma: float, lam: float) -> tuple[np.ndarray, np.ndarray]:
    """Generalised advantage estimation over time-major arrays ``(T, ...)``.

        delta_t = r_t + gamma (1 - terminated_t) V'_t - V_t
        A_t     = delta_t + gamma lam (1 - done_t) A_{t+1},    A_T = 0
        R_t     = A_t + V_t                                    (the value target)

    ``next_values`` V'_t is the value of the state after step t: V(s_{t+1}) inside an episode, the value of
    the final state when the episode was truncated at t (time limit: bootstrapped), anything when it
    terminated (multiplied by 0). ``done`` = terminated or truncated cuts the recursion at episode ends.
    Values are in reward units (denormalised)."""
    adv = np.zeros_like(values, dtype=np.float64)
    last = np.zeros(values.shape[1:], dtype=np.float64)
    for t in range(len(rewards) - 1, -1, -1):
        delta = rewards[t] + gamma * (1.0 - terminated[t]) * next_values[t] - values[t]
        last = delta + gamma * lam * (1.0 - done[t]) * last
        adv[t] = last
    return adv, adv + values
