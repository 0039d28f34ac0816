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

from trainers.buffer import BATCH_KEYS_T, concat_batches
from trainers.nets import Actor, sample_masked

N_ACTIONS = 5
KIN_ROWS, KIN_FEATURES = 5, 5  # the env's Kinematics observation: 5 vehicles x (presence, x, y, vx, vy)
KIN_DIM = KIN_ROWS * KIN_FEATURES
INTENT_NEIGHBOURS = 2  # [-] neighbours whose intents a CAV observes
INTENT_SAMPLES = (6, 15, 24)  # [samples] of the shared intent (3 samples per decision)
INTENT_SCALE = (150.0, 12.0)  # [m] x and y scaling, the observation's features_range
INTENT_DIM = INTENT_NEIGHBOURS * (1 + 2 * len(INTENT_SAMPLES))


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
        scale = np.array(INTENT_SCALE)
        dist = np.linalg.norm(pos[:, None] - pos[None], axis=-1)  # (n, n)
        np.fill_diagonal(dist, np.inf)
        for i in range(n):
            nearest = np.argsort(dist[i], kind="stable")[: min(INTENT_NEIGHBOURS, n - 1)]
            for m, j in enumerate(nearest):
                rel = (intent_xy[j] - pos[i]) / scale  # (S, 2)
                w = 1 + 2 * len(INTENT_SAMPLES)
                out[i, m * w] = 1.0
                out[i, m * w + 1: (m + 1) * w] = rel.reshape(-1)
        return out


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
        e, n = len(self.slots), s.n_slots
        b = {
            "obs": np.zeros((n_steps, e, n, s.obs_dim), np.float32),
            "share_obs": np.zeros((n_steps, e, n, s.share_dim), np.float32),
            "avail": np.zeros((n_steps, e, n, N_ACTIONS), np.float32),
            "actions": np.zeros((n_steps, e, n), np.int64),
            "logp": np.zeros((n_steps, e, n), np.float32),
            "executed": np.zeros((n_steps, e, n), np.int64),
            "intervened": np.zeros((n_steps, e, n), np.float32),
            "uncertified": np.zeros((n_steps, e, n), np.float32),
            "rewards": np.zeros((n_steps, e, n), np.float32),
            "active": np.zeros((n_steps, e, n), np.float32),
            "terminated": np.zeros((n_steps, e), np.float32),
            "truncated": np.zeros((n_steps, e), np.float32),
            "trunc_share_obs": np.zeros((n_steps, e, n, s.share_dim), np.float32),
        }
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


class LocalRollouts:
    """All envs in this process."""

    def __init__(self, spec: EnvSpec, n_envs: int) -> None:
        self.worker = EnvWorker(spec, list(range(n_envs)))

    def collect(self, actor_state: dict, n_steps: int) -> dict:
        return self.worker.collect({k: v.cpu() for k, v in actor_state.items()}, n_steps)

    def get_state(self) -> list[bytes]:
        return self.worker.get_state()

    def set_state(self, states: list[bytes]) -> None:
        self.worker.set_state(states)

    def close(self) -> None:
        pass


class RayRollouts:
    """Envs split into contiguous groups, one Ray actor per group (each with its envs, their shields and a CPU
    copy of the actor); the update stays in the driver. ``address``: None starts a local Ray with
    ``num_cpus = n_workers``; "auto" joins a running cluster."""

    def __init__(self, spec: EnvSpec, n_envs: int, n_workers: int, address: str | None = None) -> None:
        import ray

        if not ray.is_initialized():
            if address:
                ray.init(address=address, include_dashboard=False, log_to_driver=False)
            else:
                ray.init(num_cpus=n_workers, include_dashboard=False, log_to_driver=False)
        n_workers = max(1, min(n_workers, n_envs))
        groups = np.array_split(np.arange(n_envs), n_workers)
        remote = ray.remote(num_cpus=1)(EnvWorker)
        self.sizes = [len(g) for g in groups]
        self.workers = [remote.remote(spec, [int(k) for k in g]) for g in groups]
        self.ray = ray

    def collect(self, actor_state: dict, n_steps: int) -> dict:
        ref = self.ray.put({k: v.cpu() for k, v in actor_state.items()})
        return concat_batches(self.ray.get([w.collect.remote(ref, n_steps) for w in self.workers]))

    def get_state(self) -> list[bytes]:
        return [b for part in self.ray.get([w.get_state.remote() for w in self.workers]) for b in part]

    def set_state(self, states: list[bytes]) -> None:
        if len(states) != sum(self.sizes):
            raise ValueError(f"state: {len(states)} env states for {sum(self.sizes)} envs")
        offsets = np.cumsum([0] + self.sizes)
        self.ray.get([w.set_state.remote(states[offsets[i]: offsets[i + 1]]) for i, w in enumerate(self.workers)])

    def close(self) -> None:
        for w in self.workers:
            self.ray.kill(w)
        self.workers = []


def make_rollouts(spec: EnvSpec, n_envs: int, ray: bool = False, n_workers: int = 2, address: str | None = None):
    """The rollout backend of a run (same interface: ``collect``, ``get_state``, ``set_state``, ``close``)."""
    if ray:
        return RayRollouts(spec, n_envs, n_workers, address)
    return LocalRollouts(spec, n_envs)


__all__ = ["BATCH_KEYS_T", "EnvSpec", "EnvWorker", "LocalRollouts", "RayRollouts", "make_env", "make_rollouts"]
