"""Rollouts: E merge envs stepped by the current actor, behind one interface, in-process or on Ray actors.

    rollouts = make_rollouts(spec, n_envs=8)            # LocalRollouts; ray=True: RayRollouts
    batch = rollouts.collect(actor.state_dict(), 125)   # dict of numpy arrays, see trainers.buffer
    states = rollouts.get_state(); rollouts.set_state(states)   # exact resume (envs, shields, RNGs)

Every env k owns everything random about it: its env (seeded per episode from (seed, k, episode)), its
shield (seeded from (seed, k)) and the generator that samples its actions (from (seed, k)); the actor is
evaluated on one env's CAVs at a time. So an env's trajectory does not depend on which process steps it or
on how many envs share that process, and the Ray backend gives the same batch as the local one.

Observation of CAV slot i (N = ``n_slots`` slots, CAVs in ``env.controlled_vehicles`` order, the rest padding):

    obs_i   = [ kinematics (5 x 5 highway-env Kinematics rows, flattened) | slot one-hot (N, optional)
                | shared intents (optional) ]
    share_i = [ kinematics of every slot (N x 25, zeros for padding) | slot one-hot (N) | kinematics of i ]

Shared intents (the IGM, ``intents=True``): the latest intents the CAVs shared, i.e. the final trajectories of
the shield's last correction (``ShieldResult.trajectories``, made when the previous action was chosen). For
the ``INTENT_NEIGHBOURS`` CAVs nearest to i (by current distance), each neighbour j contributes 7 numbers:

    [1, (x_j(t_k) - x_i) / 150, (y_j(t_k) - y_i) / 12  for t_k in INTENT_SAMPLES]

positions of j's intent at samples 6, 15 and 24 of the last correction (1, 4 and 7 decisions after now, at
3 samples per decision) relative to i's current position, scaled like the observation's x / y ranges
(150 m, 12 m); zeros for a missing neighbour and at the first decision of an episode.
"""

from __future__ import annotations

import pickle
from dataclasses import asdict, dataclass, field

import gymnasium as gym
import numpy as np
import torch

# the actor's input layout, shared with the shipped policies that play it
from shieldpis.policy import (
    INTENT_DIM,
    INTENT_NEIGHBOURS,
    INTENT_SAMPLES,
    INTENT_SCALE,
    KIN_DIM,
    N_ACTIONS,
    neighbour_intents,
)
from trainers.buffer import BATCH_KEYS_T, concat_batches
from trainers.nets import Actor, sample_masked


@dataclass(frozen=True)
class EnvSpec:
    """Everything that defines the envs of a run (picklable, sent to Ray workers)."""

    seed: int = 0
    mode: str = "easy"  # "easy" | "hard"
    traffic: str = "homogeneous"
    shield: str = "off"  # "off" (no shield) or a registered shield name
    shield_config: dict = field(default_factory=dict)
    intents: bool = False  # observe neighbours' shared intents (the IGM)
    agent_id: bool = True  # slot one-hot in the actor input
    n_slots: int = 6  # CAV slots (the env's largest CAV count, so easy and hard runs share networks)
    reward: str = "global"  # "global": the env's mean CAV reward for every CAV; "agent": each CAV's own
    reward_scale: float = 0.05  # rewards are multiplied by this (the released code divides by 20)
    intervention_penalty: float = 0.0  # subtracted from the reward (before scaling) of a CAV the shield corrected
    duration: int = 100  # [decisions] episode length
    hidden: tuple[int, ...] = (128, 128)
    sim: str = "reference"  # "reference" (highway-env, one env at a time) | "fast" (shieldpis.envs.fast_merge)

    @property
    def obs_dim(self) -> int:
        return KIN_DIM + (self.n_slots if self.agent_id else 0) + (INTENT_DIM if self.intents else 0)

    @property
    def share_dim(self) -> int:
        return self.n_slots * KIN_DIM + self.n_slots + KIN_DIM

    @property
    def wrapper_shield(self) -> str | None:
        """The shield the env is wrapped with: the run's, or ``none`` when intents are needed without one."""
        if self.shield != "off":
            return self.shield
        return "none" if self.intents else None

    def to_dict(self) -> dict:
        return asdict(self)


def _seed(*parts: int) -> int:
    return int(np.random.SeedSequence([int(p) for p in parts]).generate_state(1)[0])


def make_env(spec: EnvSpec, k: int):
    """Env k of a run: the reference env, wrapped with the run's shield (seeded from (seed, k))."""
    import shieldpis  # noqa: F401  (registers the env)
    from shieldpis import make_shield
    from shieldpis.wrappers import ShieldWrapper

    env = gym.make("shieldpis/Merge-v0", config={"mode": spec.mode, "traffic": spec.traffic,
                                                  "duration": spec.duration}, disable_env_checker=True)
    name = spec.wrapper_shield
    if name is None:
        return env
    cfg = dict(spec.shield_config)
    try:
        shield = make_shield(name, seed=_seed(spec.seed, k, 7), **cfg)
    except ValueError as err:
        if not str(err).startswith("seed"):
            raise
        shield = make_shield(name, **cfg)
    return ShieldWrapper(env, shield)


class Encoder:
    """Turns an env's observation tuple and state into the padded per-slot arrays (module docstring)."""

    def __init__(self, spec: EnvSpec) -> None:
        self.spec = spec
        self.eye = np.eye(spec.n_slots, dtype=np.float32)

    def __call__(self, env, obs, result=None) -> dict:
        """``result``: the shield's last ShieldResult of this episode (None at its first decision)."""
        s = self.spec
        n = len(obs)
        if n > s.n_slots:
            raise ValueError(f"n_slots: the env has {n} CAVs but the run has {s.n_slots} slots")
        kin = np.zeros((s.n_slots, KIN_DIM), dtype=np.float32)
        kin[:n] = np.stack([np.asarray(o, dtype=np.float32).reshape(-1) for o in obs])
        parts = [kin]
        if s.agent_id:
            parts.append(self.eye)
        if s.intents:
            parts.append(self.intent_features(env, n, result))
        local = np.concatenate(parts, axis=1)
        flat = np.broadcast_to(kin.reshape(1, -1), (s.n_slots, s.n_slots * KIN_DIM))
        share = np.concatenate([flat, self.eye, kin], axis=1)
        active = np.zeros(s.n_slots, dtype=np.float32)
        active[:n] = 1.0
        return {"obs": local, "share_obs": share, "active": active}

    def intent_features(self, env, n: int, result) -> np.ndarray:
        out = np.zeros((self.spec.n_slots, INTENT_DIM), dtype=np.float32)
        if result is None or n < 2:
            return out
        traj = result.trajectories
        pos = np.array([v.position for v in env.unwrapped.controlled_vehicles], dtype=np.float64)  # (n, 2)
        rows = [traj.ids.index(f"cav{j}") for j in range(n)]
        samples = [min(k, traj.n_samples - 1) for k in INTENT_SAMPLES]
        intent_xy = traj.states[rows][:, samples, :2]  # (n, S, 2)
        return neighbour_intents(self.spec.n_slots, pos, intent_xy)


def _empty_batch(spec: EnvSpec, n_steps: int, n_envs: int) -> dict:
    """Zeroed batch arrays of ``n_steps`` steps of ``n_envs`` envs with ``spec.n_slots`` CAV slots each."""
    t, e, n = n_steps, n_envs, spec.n_slots
    return {
        "obs": np.zeros((t, e, n, spec.obs_dim), np.float32),
        "share_obs": np.zeros((t, e, n, spec.share_dim), np.float32),
        "avail": np.zeros((t, e, n, N_ACTIONS), np.float32),
        "actions": np.zeros((t, e, n), np.int64),
        "logp": np.zeros((t, e, n), np.float32),
        "executed": np.zeros((t, e, n), np.int64),
        "intervened": np.zeros((t, e, n), np.float32),
        "uncertified": np.zeros((t, e, n), np.float32),
        "rewards": np.zeros((t, e, n), np.float32),
        "active": np.zeros((t, e, n), np.float32),
        "terminated": np.zeros((t, e), np.float32),
        "truncated": np.zeros((t, e), np.float32),
        "trunc_share_obs": np.zeros((t, e, n, spec.share_dim), np.float32),
    }


class EnvSlot:
    """One env and everything random about it; pickled whole for checkpoints."""

    def __init__(self, spec: EnvSpec, k: int) -> None:
        self.k, self.base_seed = k, spec.seed
        self.env = make_env(spec, k)
        self.rng = np.random.default_rng(_seed(spec.seed, k, 3))
        self.episode = 0
        self.reset_env(Encoder(spec))

    def reset_env(self, encode: Encoder) -> None:
        obs, info = self.env.reset(seed=_seed(self.base_seed, self.k, self.episode) % 2 ** 31)
        self.episode += 1
        self.cur = encode(self.env, obs)
        self.cur["avail"] = self._avail(info, len(obs))
        self.stats = {"reward": 0.0, "length": 0, "speed": 0.0, "interventions": 0, "uncertified": 0,
                      "decisions": 0, "crashed": False, "n_cavs": len(obs)}

    def _avail(self, info, n: int) -> np.ndarray:
        avail = np.ones((len(self.cur["active"]), N_ACTIONS), dtype=np.float32)
        avail[:n] = info["action_mask"]
        return avail


class EnvWorker:
    """Steps a group of envs with a CPU copy of the actor (in-process, or inside a Ray actor)."""

    def __init__(self, spec: EnvSpec, env_indices: list[int]) -> None:
        torch.set_num_threads(1)
        self.spec = spec
        self.encode = Encoder(spec)
        self.slots = [EnvSlot(spec, int(k)) for k in env_indices]
        self.actor = Actor(spec.obs_dim, spec.hidden)

    def get_state(self) -> list[bytes]:
        return [pickle.dumps(s) for s in self.slots]

    def set_state(self, states: list[bytes]) -> None:
        if len(states) != len(self.slots):
            raise ValueError(f"state: {len(states)} env states for {len(self.slots)} envs")
        self.slots = [pickle.loads(b) for b in states]

    @torch.no_grad()
    def collect(self, actor_state: dict, n_steps: int) -> dict:
        s = self.spec
        self.actor.load_state_dict(actor_state)
        e = len(self.slots)
        b = _empty_batch(s, n_steps, e)
        episodes = []
        for t in range(n_steps):
            for j, slot in enumerate(self.slots):
                ep = self._step(slot, t, j, b)
                if ep is not None:
                    episodes.append(ep)
        b["last_share_obs"] = np.stack([sl.cur["share_obs"] for sl in self.slots])
        b["last_active"] = np.stack([sl.cur["active"] for sl in self.slots])
        b["episodes"] = episodes
        return b

    def _step(self, slot: EnvSlot, t: int, j: int, b: dict) -> dict | None:
        s, cur = self.spec, slot.cur
        logits = self.actor(torch.from_numpy(cur["obs"]), torch.from_numpy(cur["avail"])).numpy()
        actions, logp = sample_masked(logits, slot.rng)
        n = int(cur["active"].sum())
        for key in ("obs", "share_obs", "avail", "active"):
            b[key][t, j] = cur[key]
        b["actions"][t, j], b["logp"][t, j] = actions, logp
        obs, reward, terminated, truncated, info = slot.env.step(tuple(int(a) for a in actions[:n]))
        sh = info.get("shield")
        if sh is not None:
            executed = np.array(sh["executed"])
            intervened = np.array(sh["intervened"], dtype=np.float32)
            uncertified = 1.0 - np.array(sh["certified"], dtype=np.float32)
        else:
            executed, intervened, uncertified = actions[:n], np.zeros(n, np.float32), np.ones(n, np.float32)
        b["executed"][t, j, :n], b["intervened"][t, j, :n], b["uncertified"][t, j, :n] = (
            executed, intervened, uncertified)
        base = np.full(n, reward) if s.reward == "global" else np.asarray(info["agents_rewards"], np.float64)
        b["rewards"][t, j, :n] = (base - s.intervention_penalty * intervened) * s.reward_scale
        st = slot.stats
        st["reward"] += float(reward)
        st["length"] += 1
        st["speed"] += float(info["average_speed"])
        st["interventions"] += int(intervened.sum())
        st["uncertified"] += int(uncertified.sum())
        st["decisions"] += n
        st["crashed"] = st["crashed"] or bool(info["crashed"])
        done = terminated or truncated
        b["terminated"][t, j], b["truncated"][t, j] = float(terminated), float(truncated and not terminated)
        if not done:
            slot.cur = self.encode(slot.env, obs, getattr(slot.env, "last_result", None))
            slot.cur["avail"] = slot._avail(info, len(obs))
            return None
        if truncated and not terminated:
            b["trunc_share_obs"][t, j] = self.encode(slot.env, obs, None)["share_obs"]
        ep = dict(st, env=slot.k, speed=st["speed"] / st["length"])
        slot.reset_env(self.encode)
        return ep


class FastWorker:
    """Steps its envs as the scenes of one :class:`shieldpis.envs.fast_merge.FastMergeEnv` (batched simulation
    and, for the SEM, batched shielding), with the same observation encoding and batch layout as
    :class:`EnvWorker`. Shared intents are the IGM roll-outs (:func:`shieldpis.intent.rollout_cavs`) of the
    executed actions from the state they were decided in (a CAV's intent in the shield's joint roll-out is
    the same unless it crashes within the horizon). The shield is one object for the worker's scenes, so its
    tie-noise draws depend on how scenes are grouped: the same seed and worker count give the same run."""

    def __init__(self, spec: EnvSpec, env_indices: list[int]) -> None:
        from shieldpis import make_shield
        from shieldpis.envs import make_fast_merge

        torch.set_num_threads(1)
        self.spec = spec
        self.indices = [int(k) for k in env_indices]
        shield = None
        if spec.shield != "off":
            try:
                shield = make_shield(spec.shield, seed=_seed(spec.seed, self.indices[0], 7), **spec.shield_config)
            except ValueError as err:
                if not str(err).startswith("seed"):
                    raise
                shield = make_shield(spec.shield, **spec.shield_config)
        self.env = make_fast_merge(num_envs=len(self.indices), mode=spec.mode, traffic=spec.traffic, shield=shield,
                                   config={"duration": spec.duration})
        obs, info = self.env.reset(seed=[_seed(spec.seed, k, 0) % 2 ** 31 for k in self.indices])
        self.rngs = [np.random.default_rng(_seed(spec.seed, k, 3)) for k in self.indices]
        self.intent_xy = None  # (K, C, S, 2) the latest shared intents, NaN rows where none
        self.cur = self._encode(obs, info["agents_mask"], info["action_mask"])
        self.stats = [self._fresh_stats() for _ in self.indices]
        self.actor = Actor(spec.obs_dim, spec.hidden)

    @staticmethod
    def _fresh_stats() -> dict:
        return {"reward": 0.0, "length": 0, "speed": 0.0, "interventions": 0, "uncertified": 0, "decisions": 0,
                "crashed": False}

    def get_state(self) -> list[bytes]:
        return [pickle.dumps((self.env, self.rngs, self.intent_xy, self.cur, self.stats))]

    def set_state(self, states: list[bytes]) -> None:
        if len(states) != 1:
            raise ValueError(f"state: {len(states)} states for one fast-sim worker")
        self.env, self.rngs, self.intent_xy, self.cur, self.stats = pickle.loads(states[0])

    def _encode(self, obs: np.ndarray, agents_mask: np.ndarray, action_mask: np.ndarray) -> dict:
        s = self.spec
        k, c = obs.shape[:2]
        if c > s.n_slots:
            raise ValueError(f"n_slots: the env has {c} CAV slots but the run has {s.n_slots}")
        kin = np.zeros((k, s.n_slots, KIN_DIM), np.float32)
        kin[:, :c] = obs.reshape(k, c, KIN_DIM)
        active = np.zeros((k, s.n_slots), np.float32)
        active[:, :c] = agents_mask
        eye = np.broadcast_to(np.eye(s.n_slots, dtype=np.float32), (k, s.n_slots, s.n_slots))
        parts = [kin] + ([eye] if s.agent_id else [])
        if s.intents:
            parts.append(self._intent_features(agents_mask))
        flat = np.broadcast_to(kin.reshape(k, 1, -1), (k, s.n_slots, s.n_slots * KIN_DIM))
        avail = np.ones((k, s.n_slots, N_ACTIONS), np.float32)
        avail[:, :c] = np.where(agents_mask[..., None], action_mask, 1)
        return {"obs": np.concatenate(parts, -1), "share_obs": np.concatenate([flat, eye, kin], -1),
                "active": active, "avail": avail}

    def _intent_features(self, valid: np.ndarray) -> np.ndarray:
        """(K, N, INTENT_DIM), as :meth:`Encoder.intent_features` on the batch."""
        k, c = valid.shape
        out = np.zeros((k, self.spec.n_slots, INTENT_DIM), np.float32)
        if self.intent_xy is None or c < 2:
            return out
        st = self.env.state
        pos = np.stack([st.x[:, :c], st.y[:, :c]], -1)  # (K, C, 2)
        have = valid & ~np.isnan(self.intent_xy[:, :, 0, 0])  # (K, C) neighbours with a shared intent
        dist = np.linalg.norm(pos[:, :, None] - pos[:, None], axis=-1)  # (K, C, C)
        dist = np.where(have[:, None, :] & valid[:, :, None], dist, np.inf)
        dist[:, np.arange(c), np.arange(c)] = np.inf
        order = np.argsort(dist, axis=-1, kind="stable")[:, :, :INTENT_NEIGHBOURS]  # (K, C, M)
        m = order.shape[-1]
        present = np.take_along_axis(dist, order, -1) < np.inf  # (K, C, M)
        xy = self.intent_xy[np.arange(k)[:, None, None], order]  # (K, C, M, S, 2)
        rel = (xy - pos[:, :, None, None, :]) / np.array(INTENT_SCALE)
        w = 1 + 2 * len(INTENT_SAMPLES)
        feats = np.zeros((k, c, INTENT_NEIGHBOURS, w), np.float32)
        feats[:, :, :m, 0] = present
        feats[:, :, :m, 1:] = np.where(present[..., None], rel.reshape(k, c, m, -1), 0.0)
        out[:, :c] = feats.reshape(k, c, -1)
        return out

    def _igm(self, state, executed: np.ndarray, valid: np.ndarray) -> np.ndarray:
        """Intent positions (K, C, S, 2) of the executed actions from ``state`` (NaN for invalid slots)."""
        from shieldpis.intent import DEFAULT_HORIZON, action_schedule, rollout_cavs
        from shieldpis.scene import CAV_TARGET_SPEEDS

        k, c = executed.shape
        out = np.full((k, c, len(INTENT_SAMPLES), 2), np.nan)
        e_idx, c_idx = np.nonzero(valid)
        if not len(e_idx):
            return out

        def col(a):
            return a[e_idx, c_idx]

        env = self.env
        states, _, _ = rollout_cavs(env.road, col(state.x), col(state.y), col(state.heading), col(state.speed),
                                    col(state.length), col(state.target_lane), col(state.target_speed),
                                    col(state.crashed), np.asarray(CAV_TARGET_SPEEDS),
                                    action_schedule(executed[e_idx, c_idx], DEFAULT_HORIZON, "repeat"),
                                    env.frames, env.dt, impact_x=col(state.impact_x), impact_y=col(state.impact_y))
        samples = [min(t, states.shape[1] - 1) for t in INTENT_SAMPLES]
        out[e_idx, c_idx] = states[:, samples, :2]
        return out

    @torch.no_grad()
    def play(self, actor_state: dict, seeds: list[int]) -> list[dict]:
        """One episode per scene from ``seeds`` (as many as this worker's scenes) with the deterministic
        (argmax) policy; the scenes' statistics, as :meth:`collect`'s ``episodes``. The worker's training state
        (env, generators, intents) is left as it was."""
        if len(seeds) != len(self.indices):
            raise ValueError(f"seeds: {len(seeds)} seeds for {len(self.indices)} scenes")
        saved = pickle.dumps((self.env, self.rngs, self.intent_xy, self.cur, self.stats))
        try:
            obs, info = self.env.reset(seed=[int(s) for s in seeds])
            self.intent_xy = None
            self.cur = self._encode(obs, info["agents_mask"], info["action_mask"])
            self.stats = [self._fresh_stats() for _ in self.indices]
            finished: dict[int, dict] = {}
            while len(finished) < len(seeds):
                for ep in self.collect(actor_state, 1, deterministic=True)["episodes"]:
                    finished.setdefault(self.indices.index(ep["env"]), ep)
            return [finished[j] for j in range(len(seeds))]
        finally:
            self.env, self.rngs, self.intent_xy, self.cur, self.stats = pickle.loads(saved)

    @torch.no_grad()
    def collect(self, actor_state: dict, n_steps: int, deterministic: bool = False) -> dict:
        s = self.spec
        self.actor.load_state_dict(actor_state)
        k, n = len(self.indices), s.n_slots
        c = self.env.max_cavs
        b = _empty_batch(s, n_steps, k)
        episodes = []
        for t in range(n_steps):
            cur = self.cur
            for key in ("obs", "share_obs", "avail", "active"):
                b[key][t] = cur[key]
            logits = self.actor(torch.from_numpy(cur["obs"]), torch.from_numpy(cur["avail"])).numpy()  # (K, N, 5)
            u = np.stack([rng.random(n) for rng in self.rngs])  # (K, N): each env's own draws, as EnvWorker
            a, lp = sample_masked(logits.reshape(k * n, N_ACTIONS), uniforms=u.reshape(-1))
            if deterministic:
                a = logits.reshape(k * n, N_ACTIONS).argmax(-1)
            b["actions"][t], b["logp"][t] = a.reshape(k, n), lp.reshape(k, n)
            valid = cur["active"][:, :c] > 0
            before = self.env.state
            obs, reward, terminated, truncated, info = self.env.step(b["actions"][t, :, :c])
            sh = info.get("shield")
            if sh is not None:
                executed, intervened = sh["executed"], sh["intervened"].astype(np.float32)
                uncertified = (~sh["certified"]).astype(np.float32)
            else:
                executed = b["actions"][t, :, :c]
                intervened, uncertified = np.zeros((k, c), np.float32), np.ones((k, c), np.float32)
            b["executed"][t, :, :c] = np.where(valid, executed, 0)
            b["intervened"][t, :, :c] = intervened * valid
            b["uncertified"][t, :, :c] = uncertified * valid
            done = terminated | truncated
            final = info.get("final_info")
            agents_rewards = np.where(done[:, None], final["agents_rewards"], info["agents_rewards"]) if done.any() \
                else info["agents_rewards"]
            avg_speed = np.where(done, final["average_speed"], info["average_speed"]) if done.any() \
                else info["average_speed"]
            base = np.repeat(np.asarray(reward, np.float64)[:, None], c, 1) if s.reward == "global" else agents_rewards
            b["rewards"][t, :, :c] = np.where(valid, (base - s.intervention_penalty * intervened) * s.reward_scale, 0)
            b["terminated"][t], b["truncated"][t] = terminated, truncated & ~terminated
            if s.intents:
                self.intent_xy = self._igm(before, executed, valid)
                self.intent_xy[done] = np.nan
            self.cur = self._encode(obs, info["agents_mask"], info["action_mask"])
            for j in range(k):
                st = self.stats[j]
                nj = int(valid[j].sum())
                st["reward"] += float(reward[j])
                st["length"] += 1
                st["speed"] += float(avg_speed[j])
                st["interventions"] += int(intervened[j].sum())
                st["uncertified"] += int((uncertified[j] * valid[j]).sum())
                st["decisions"] += nj
                st["crashed"] = st["crashed"] or bool(terminated[j])
                if not done[j]:
                    continue
                if truncated[j] and not terminated[j]:
                    fo = info["final_obs"][j][None]
                    b["trunc_share_obs"][t, j] = self._encode_final(fo, final["agents_mask"][j][None])
                episodes.append(dict(st, env=self.indices[j], n_cavs=nj, speed=st["speed"] / st["length"]))
                self.stats[j] = self._fresh_stats()
        b["last_share_obs"] = self.cur["share_obs"].copy()
        b["last_active"] = self.cur["active"].copy()
        b["episodes"] = episodes
        return b

    def _encode_final(self, obs: np.ndarray, agents_mask: np.ndarray) -> np.ndarray:
        s = self.spec
        kin = np.zeros((1, s.n_slots, KIN_DIM), np.float32)
        kin[:, : obs.shape[1]] = obs.reshape(1, obs.shape[1], KIN_DIM) * agents_mask[..., None]
        eye = np.eye(s.n_slots, dtype=np.float32)[None]
        flat = np.broadcast_to(kin.reshape(1, 1, -1), (1, s.n_slots, s.n_slots * KIN_DIM))
        return np.concatenate([flat, eye, kin], -1)[0]


def _worker_class(spec: EnvSpec):
    if spec.sim not in ("reference", "fast"):
        raise ValueError(f"sim: must be reference or fast, got {spec.sim!r}")
    return FastWorker if spec.sim == "fast" else EnvWorker


class LocalRollouts:
    """All envs in this process. On the fast simulator the envs are split into ``groups`` contiguous batches,
    each with its own shield, exactly as :class:`RayRollouts` splits them into workers: the SEM's tie noise is
    drawn per batch, so the same seed and the same ``--ray-workers`` give the same batches locally and on Ray."""

    def __init__(self, spec: EnvSpec, n_envs: int, groups: int = 1) -> None:
        cls = _worker_class(spec)
        if spec.sim == "fast":
            parts = np.array_split(np.arange(n_envs), max(1, min(groups, n_envs)))
            self.workers = [cls(spec, [int(k) for k in g]) for g in parts]
        else:
            self.workers = [cls(spec, list(range(n_envs)))]
        self.fast = spec.sim == "fast"

    @property
    def worker(self):  # the single worker of a reference-env run
        return self.workers[0]

    def collect(self, actor_state: dict, n_steps: int) -> dict:
        actor_state = {k: v.cpu() for k, v in actor_state.items()}
        parts = [w.collect(actor_state, n_steps) for w in self.workers]
        return parts[0] if len(parts) == 1 else concat_batches(parts)

    def get_state(self) -> list[bytes]:
        return [b for w in self.workers for b in w.get_state()]

    def set_state(self, states: list[bytes]) -> None:
        if len(self.workers) == 1:
            self.workers[0].set_state(states)
            return
        if len(states) != len(self.workers):  # fast sim: one state per batch
            raise ValueError(f"state: {len(states)} states for {len(self.workers)} fast-sim batches")
        for w, st in zip(self.workers, states):
            w.set_state([st])

    def close(self) -> None:
        pass


class RayRollouts:
    """Envs split into contiguous groups, one Ray actor per group (each with its envs, their shields and a CPU
    copy of the actor); the update stays in the driver. ``address``: None starts a local Ray with
    ``num_cpus = n_workers``; "auto" joins a running cluster."""

    def __init__(self, spec: EnvSpec, n_envs: int, n_workers: int, address: str | None = None) -> None:
        try:
            import ray
        except ImportError:
            raise ValueError("ray: not installed (pip install -e '.[ray]')") from None

        if not ray.is_initialized():
            if address:
                ray.init(address=address, include_dashboard=False, log_to_driver=False)
            else:
                ray.init(num_cpus=n_workers, include_dashboard=False, log_to_driver=False)
        n_workers = max(1, min(n_workers, n_envs))
        groups = np.array_split(np.arange(n_envs), n_workers)
        remote = ray.remote(num_cpus=1)(_worker_class(spec))
        self.sizes = [len(g) for g in groups]
        self.fast = spec.sim == "fast"
        self.workers = [remote.remote(spec, [int(k) for k in g]) for g in groups]
        self.ray = ray

    def collect(self, actor_state: dict, n_steps: int) -> dict:
        ref = self.ray.put({k: v.cpu() for k, v in actor_state.items()})
        return concat_batches(self.ray.get([w.collect.remote(ref, n_steps) for w in self.workers]))

    def get_state(self) -> list[bytes]:
        return [b for part in self.ray.get([w.get_state.remote() for w in self.workers]) for b in part]

    def set_state(self, states: list[bytes]) -> None:
        sizes = [1] * len(self.sizes) if self.fast else self.sizes  # fast sim: one state per worker
        if len(states) != sum(sizes):
            raise ValueError(f"state: {len(states)} states for {sum(sizes)} (envs or fast-sim workers)")
        offsets = np.cumsum([0] + sizes)
        self.ray.get([w.set_state.remote(states[offsets[i]: offsets[i + 1]]) for i, w in enumerate(self.workers)])

    def close(self) -> None:
        for w in self.workers:
            self.ray.kill(w)
        self.workers = []


def make_rollouts(spec: EnvSpec, n_envs: int, ray: bool = False, n_workers: int = 2, address: str | None = None):
    """The rollout backend of a run (same interface: ``collect``, ``get_state``, ``set_state``, ``close``)."""
    if ray:
        return RayRollouts(spec, n_envs, n_workers, address)
    return LocalRollouts(spec, n_envs, groups=n_workers)


__all__ = ["BATCH_KEYS_T", "EnvSpec", "EnvWorker", "FastWorker", "LocalRollouts", "RayRollouts", "make_env",
           "make_rollouts"]
