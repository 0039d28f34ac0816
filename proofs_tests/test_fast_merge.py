"""Tests of the batched fast simulator (``shieldpis.envs.fast_merge``) and the batched shields
(``shieldpis.shields.batch``), against the reference env on the real highway-env and the per-scene shields.

Exact comparisons throughout (==): the fast simulator reproduces the reference env bit for bit.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode

import shieldpis
from shieldpis import ENV_ID, make_shield
from shieldpis.bench_parity import run_parity
from shieldpis.envs import make_fast_merge
from shieldpis.envs.fast_merge import FastMergeEnv
from shieldpis.predict import joint_rollout
from shieldpis.shields.batch import correct_batch, correct_state
from shieldpis.wrappers import ShieldWrapper

MODES = [("easy", "homogeneous"), ("hard", "homogeneous")]
OTHER_TRAFFIC = [("easy", "heterogeneous"), ("hard", "heterogeneous"), ("easy", "released"), ("hard", "released")]


def _random_actions(env: FastMergeEnv, seed: int, steps: int) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 5, size=(steps, env.num_envs, env.max_cavs))


def _result_dict(result) -> dict:
    d = result.to_dict()
    d.pop("timing_ms")
    return d


# ------------------------------------------------------------------------------------------ parity


@pytest.mark.parametrize(("mode", "traffic"), MODES)
def test_same_seed_and_actions_give_the_reference_episode(mode, traffic):
    report = run_parity(mode, traffic, episodes=20, seed=1000, steps=60)
    assert report.decisions > 20 * 10
    assert report.divergent == [], [d.line() for d in report.divergent]


@pytest.mark.parametrize(("mode", "traffic"), OTHER_TRAFFIC)
def test_every_traffic_mix_gives_the_reference_episode(mode, traffic):
    report = run_parity(mode, traffic, episodes=5, seed=2000, steps=40)
    assert report.divergent == [], [d.line() for d in report.divergent]


def test_paper_reward_and_other_weights_give_the_reference_episode():
    config = {"reward": "paper", "headway_time": 1.5, "MERGING_LANE_COST": 2.0}
    report = run_parity("hard", "heterogeneous", episodes=5, seed=3000, steps=40, config=config)
    assert report.divergent == [], [d.line() for d in report.divergent]


def test_parity_check_sees_a_changed_reward_weight():
    """The harness compares for real: a fast env with another collision weight diverges once a CAV crashes."""
    from shieldpis import bench_parity as fast_parity

    original = fast_parity._reference_episode

    def heavier(cfg, seed, actions):
        return original({**cfg, "collision_reward": 201.0}, seed, actions)

    fast_parity._reference_episode = heavier
    try:
        report = run_parity("hard", "homogeneous", episodes=4, seed=0, steps=40)
    finally:
        fast_parity._reference_episode = original
    assert report.crashes > 0
    assert len(report.divergent) == report.crashes
    assert all("reward" in d.quantities for d in report.divergent)


def test_initial_state_is_the_reference_scene():
    from shieldpis import Scene

    fast = FastMergeEnv(4, config={"mode": "hard", "traffic": "heterogeneous"})
    fast.reset(seed=7)
    for k in range(4):
        env = gym.make(ENV_ID, config={"mode": "hard", "traffic": "heterogeneous"})
        env.reset(seed=7 + k)
        assert fast.scene(k) == Scene.from_highway_env(env)
        assert fast.hv_styles[k] == env.unwrapped.hv_styles


def test_acceleration_overrides_match_the_joint_rollout_and_the_reference_env():
    fast = FastMergeEnv(1, config={"mode": "hard", "n_cavs": 4, "n_hvs": 4})
    fast.reset(seed=3)
    ref = gym.make(ENV_ID, config={"mode": "hard", "n_cavs": 4, "n_hvs": 4}).unwrapped
    ref.reset(seed=3)
    scene = fast.scene(0)
    acc = np.full((1, 4, 3), np.nan)
    acc[0, 1] = [-3.0, -2.0, -1.0]
    acc[0, 3] = [2.0, 2.0, 2.0]
    actions = np.array([[1, 3, 4, 0]])
    traj = joint_rollout(scene, actions[0], horizon=1, accelerations={"cav1": [-3.0, -2.0, -1.0],
                                                                     "cav3": [2.0, 2.0, 2.0]})
    ref.set_acceleration_overrides({1: [-3.0, -2.0, -1.0], 3: [2.0, 2.0, 2.0]})
    ref_obs, ref_reward, *_ = ref.step(tuple(actions[0]))
    obs, reward, *_ = fast.step(actions, accelerations=acc)
    st = fast.state
    n = scene.n_vehicles
    assert np.array_equal(np.stack([st.x[0, :n], st.y[0, :n], st.heading[0, :n], st.speed[0, :n]], -1),
                          traj.states[:, -1])
    assert np.array_equal(np.stack(ref_obs), obs[0]) and ref_reward == reward[0]


# ------------------------------------------------------------------------------------------ shields


def _scenes(mode: str, n_envs: int, steps: int, seed: int):
    fast = FastMergeEnv(n_envs, config={"mode": mode, "traffic": "heterogeneous"})
    fast.reset(seed=seed)
    rng = np.random.default_rng(seed)
    scenes, actions = [], []
    for t, a in enumerate(_random_actions(fast, seed, steps)):
        fast.step(a)
        if t >= steps - 3:
            for k in range(n_envs):
                scene = fast.scene(k)
                scenes.append(scene)
                actions.append({cid: int(x) for cid, x in zip(scene.cav_ids, rng.integers(0, 5, scene.n_cavs))})
    return scenes, actions


@pytest.mark.parametrize("config", [{}, {"safety_distance": 0.5, "fallback": "max-margin"},
                                    {"intent_model": "once", "horizon": 5}])
def test_batched_sem_gives_the_per_scene_results(config):
    scenes, actions = _scenes("hard", 12, 16, seed=11)
    one, batch = make_shield("sem", seed=5, **config), make_shield("sem", seed=5, **config)
    expected = [one.correct(s, a) for s, a in zip(scenes, actions)]
    got = correct_batch(batch, scenes, actions)
    assert [_result_dict(r) for r in got] == [_result_dict(r) for r in expected]
    assert [r.extra for r in got] == [r.extra for r in expected]
    assert sum(bool(r.intervened) for r in expected) >= 3  # the scenes exercise corrections
    assert one.rng.random() == batch.rng.random()  # the generator advanced alike


def test_batched_sem_with_mixed_scene_sizes_and_easy_scenes():
    scenes, actions = _scenes("easy", 10, 14, seed=4)
    scenes = scenes[::-1]
    actions = actions[::-1]
    one, batch = make_shield("sem", seed=1), make_shield("sem", seed=1)
    assert [_result_dict(r) for r in correct_batch(batch, scenes, actions)] == [
        _result_dict(one.correct(s, a)) for s, a in zip(scenes, actions)]


def test_generic_path_is_one_correct_per_scene():
    scenes, actions = _scenes("hard", 3, 5, seed=2)
    got = correct_batch(make_shield("none"), scenes, actions)
    assert [_result_dict(r) for r in got] == [_result_dict(make_shield("none").correct(s, a))
                                              for s, a in zip(scenes, actions)]
    with pytest.raises(ValueError, match="actions_list"):
        correct_batch(make_shield("sem"), scenes, actions[:-1])


@pytest.mark.parametrize("mode", ["easy", "hard"])
def test_shielded_fast_env_is_the_shield_wrapper_on_the_reference_env(mode):
    """E = 1: the same shield seed, the same proposals give the same executed actions, certificates,
    observations and rewards as ShieldWrapper around the reference env."""
    interventions = 0
    for seed in ((0,) if mode == "easy" else (0, 1)):
        fast = FastMergeEnv(1, config={"mode": mode}, shield=make_shield("sem", seed=seed))
        fast.reset(seed=seed)
        ref = ShieldWrapper(gym.make(ENV_ID, config={"mode": mode}), make_shield("sem", seed=seed))
        ref.reset(seed=seed)
        for a in _random_actions(fast, seed, 40):
            n = int(fast.n_cavs[0])
            r_obs, r_reward, r_term, r_trunc, r_info = ref.step(tuple(int(x) for x in a[0, :n]))
            obs, reward, term, trunc, info = fast.step(a)
            ended = term[0] or trunc[0]
            assert np.array_equal(np.stack(r_obs), (info["final_obs"][0] if ended else obs[0])[:n])
            assert (r_reward, r_term, r_trunc) == (reward[0], term[0], trunc[0])
            for key in ("executed", "intervened", "certified"):
                assert tuple(info["shield"][key][0, :n]) == r_info["shield"][key]
            interventions += sum(r_info["shield"]["intervened"])
            if ended:
                break
    assert interventions > 0 or mode == "easy"


def test_correct_state_decides_and_certifies_as_the_per_scene_sem():
    """correct_state (no Scene objects, far pairs pruned) gives the actions and certificates of correct."""
    fast = FastMergeEnv(10, config={"mode": "hard", "traffic": "heterogeneous"})
    fast.reset(seed=21)
    fast_shield, one = make_shield("sem", seed=2, safety_distance=0.3), make_shield("sem", seed=2,
                                                                                 safety_distance=0.3)
    changed = uncertified = 0
    for a in _random_actions(fast, 21, 15):
        scenes = [fast.scene(k) for k in range(fast.num_envs)]
        out = correct_state(fast_shield, fast.road, fast.state, fast.n_cavs, a, fast.sim)
        for k, scene in enumerate(scenes):
            n = scene.n_cavs
            result = one.correct(scene, {f"cav{i}": int(a[k, i]) for i in range(n)})
            assert [result.actions[f"cav{i}"] for i in range(n)] == out.actions[k, :n].tolist()
            assert [result.certificates[f"cav{i}"].certified for i in range(n)] == out.certified[k, :n].tolist()
        changed += int(out.intervened.sum())
        uncertified += int((~out.certified & out.valid).sum())
        fast.step(a)  # unshielded, so that scenes get into trouble
    assert changed > 0 and uncertified > 0


def test_correct_state_asks_a_shield_that_is_not_batched_scene_by_scene_and_keeps_its_answers():
    """For a shield without a batched path (the SEM under constant-velocity prediction) correct_state goes
    scene by scene: its actions and certificates are those of ``correct`` on each scene."""
    from shieldpis.shields.batch import batchable

    fast = FastMergeEnv(10, config={"mode": "hard", "traffic": "heterogeneous"})
    fast.reset(seed=21)
    shield = make_shield("sem", seed=1, prediction_model="constant-velocity")
    assert not batchable(shield)
    certified = uncertified = 0
    for a in _random_actions(fast, 21, 15):
        out = correct_state(shield, fast.road, fast.state, fast.n_cavs, a, fast.sim)
        for k in range(fast.num_envs):
            scene = fast.scene(k)
            n = scene.n_cavs
            result = shield.correct(scene, {f"cav{i}": int(a[k, i]) for i in range(n)})
            assert [result.actions[f"cav{i}"] for i in range(n)] == out.actions[k, :n].tolist()
            assert [result.certificates[f"cav{i}"].certified for i in range(n)] == out.certified[k, :n].tolist()
        certified += int((out.certified & out.valid).sum())
        uncertified += int((~out.certified & out.valid).sum())
        fast.step(a)
    assert certified > 0 and uncertified > 0


def test_correct_state_next_state_is_the_env_step():
    """The state the SEM keeps from its final roll-outs is the env step of the executed actions (for the
    envs whose episode goes on; the others are reset by the step), over enough scenes and steps that final
    roll-outs come from every source: the proposal's, a candidate batch, and a candidate equal to the current
    action after an earlier rank changed its action (its roll-out is taken from that rank's batch)."""
    fast = FastMergeEnv(256, config={"mode": "hard"})
    fast.reset(seed=0)
    plain = FastMergeEnv(256, config={"mode": "hard"})
    plain.reset(seed=0)
    shield = make_shield("sem")
    ended = 0
    for a in _random_actions(fast, 0, 80):
        out = correct_state(shield, fast.road, fast.state, fast.n_cavs, a, fast.sim)
        fast.step(out.actions)
        _, _, terminated, truncated, _ = plain.step(out.actions)
        going = ~(terminated | truncated)
        ended += int((~going).sum())
        for name in ("x", "y", "heading", "speed", "lane", "target_lane", "target_speed", "timer", "crashed"):
            assert np.array_equal(getattr(out.next_state, name)[going], getattr(plain.state, name)[going],
                                  equal_nan=True)
        assert np.array_equal(fast.state.x, plain.state.x)
    assert ended > 0


# ------------------------------------------------------------------------------------------ vector env API


def test_spaces_and_shapes():
    env = make_fast_merge(5, mode="hard", seed=0)
    obs, info = env.reset()
    assert env.num_envs == 5 and env.single_observation_space.shape == (6, 5, 5)
    assert obs.shape == (5, 6, 5, 5) and obs.dtype == np.float32 and obs in env.observation_space
    assert env.single_action_space.nvec.tolist() == [5] * 6
    obs, rewards, terminated, truncated, info = env.step(env.action_space.sample())
    assert rewards.shape == terminated.shape == truncated.shape == (5,)
    assert info["agents_rewards"].shape == (5, 6) and info["action_mask"].shape == (5, 6, 5)
    mask = info["agents_mask"]
    assert (mask.sum(axis=1) == info["n_cavs"]).all()
    assert (obs[~mask] == 0).all() and (info["agents_rewards"][~mask] == 0).all()
    assert (info["action_mask"][~mask] == [0, 1, 0, 0, 0]).all()
    assert env.metadata["autoreset_mode"] is AutoresetMode.SAME_STEP


def test_registered_vector_entry_point():
    env = gym.make_vec(shieldpis.FAST_ENV_ID, num_envs=3, config={"mode": "hard"})
    assert isinstance(env, FastMergeEnv) and env.reset(seed=0)[0].shape == (3, 6, 5, 5)


def test_same_seed_same_episodes_and_per_env_seeds():
    a, b = FastMergeEnv(3, config={"mode": "hard"}), FastMergeEnv(3, config={"mode": "hard"})
    c = FastMergeEnv(1, config={"mode": "hard"})
    obs_a, _ = a.reset(seed=40)
    obs_b, _ = b.reset(seed=[40, 41, 42])
    obs_c, _ = c.reset(seed=42)
    assert np.array_equal(obs_a, obs_b) and np.array_equal(obs_a[2], obs_c[0])
    for actions in _random_actions(a, 0, 30):
        out_a, out_b = a.step(actions), b.step(actions)
        out_c = c.step(actions[2:])
        assert np.array_equal(out_a[0], out_b[0]) and np.array_equal(out_a[1], out_b[1])
        assert np.array_equal(out_a[0][2], out_c[0][0]) and out_a[1][2] == out_c[1][0]
    other, _ = FastMergeEnv(3, config={"mode": "hard"}).reset(seed=41)
    assert not np.array_equal(other, obs_a)


def test_same_step_autoreset_returns_the_next_episode():
    """An episode that ends is reset in the same step: obs is the next episode's first observation (the
    reference env's seedless reset after it), final_obs the last one."""
    cfg = {"mode": "hard", "duration": 5}
    fast = FastMergeEnv(2, config=cfg)
    fast.reset(seed=[5, 6])
    ref = gym.make(ENV_ID, config=cfg).unwrapped
    ref.reset(seed=5)
    actions = np.ones((2, fast.max_cavs), dtype=np.int64)
    taken = 0
    for _ in range(5):
        n = len(ref.controlled_vehicles)
        r_obs, *_ = ref.step((1,) * n)
        obs, rewards, terminated, truncated, info = fast.step(actions)
        taken += 1
        if terminated[0] or truncated[0]:
            break
    assert truncated[0] or terminated[0]
    assert info["_final_obs"][0] and np.array_equal(info["final_obs"][0][:n], np.stack(r_obs))
    next_obs, _ = ref.reset()
    assert np.array_equal(obs[0, : len(next_obs)], np.stack(next_obs))
    assert info["decisions"][0] == 0 and info["final_info"]["decisions"][0] == taken


def test_next_step_autoreset_resets_on_the_following_step():
    cfg = {"mode": "hard", "duration": 3}
    fast = FastMergeEnv(2, config=cfg, autoreset_mode=AutoresetMode.NEXT_STEP)
    same = FastMergeEnv(2, config=cfg)
    fast.reset(seed=8)
    same.reset(seed=8)
    actions = np.ones((2, fast.max_cavs), dtype=np.int64)
    for _ in range(3):
        obs, rewards, terminated, truncated, info = fast.step(actions)
        s_obs, _, _, _, s_info = same.step(actions)
    assert truncated.all() and "final_obs" not in info
    assert np.array_equal(obs, np.stack(s_info["final_obs"]))
    obs, rewards, terminated, truncated, info = fast.step(actions)  # the reset step: actions ignored
    assert (rewards == 0).all() and not terminated.any() and not truncated.any()
    assert np.array_equal(obs, s_obs) and (info["decisions"] == 0).all()
    assert fast.metadata["autoreset_mode"] is AutoresetMode.NEXT_STEP


def test_render_returns_an_rgb_image():
    env = FastMergeEnv(3, config={"mode": "hard"}, render_mode="rgb_array")
    env.reset(seed=0)
    env.step(np.ones((3, 6), dtype=np.int64))
    image = env.render(index=2)
    assert image.ndim == 3 and image.shape[2] == 3 and image.dtype == np.uint8
    assert image.shape[0] > 50 and image.shape[1] > 200 and image.std() > 0
    assert FastMergeEnv(1).render() is None
    with pytest.raises(ValueError, match="index"):
        env.render(index=3)


@pytest.mark.parametrize(("kwargs", "field"), [
    ({"config": {"mode": "medium"}}, "mode"),
    ({"config": {"observation": {}}}, "observation"),
    ({"config": {"n_cavs": 9}}, "n_cavs"),
    ({"num_envs": 0}, "num_envs"),
    ({"render_mode": "human"}, "render_mode"),
])
def test_bad_config_names_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field):
        FastMergeEnv(**{"num_envs": 1, **kwargs})


def test_bad_actions_name_the_field():
    env = FastMergeEnv(2, config={"mode": "hard", "n_cavs": 3})
    env.reset(seed=0)
    with pytest.raises(ValueError, match="actions"):
        env.step(np.ones((2, 2), dtype=np.int64))
    with pytest.raises(ValueError, match=r"actions\[1, 2\]"):
        env.step(np.array([[1, 1, 1], [1, 1, 7]]))
    with pytest.raises(ValueError, match="accelerations"):
        env.step(np.ones((2, 3), dtype=np.int64), accelerations=np.zeros((2, 4)))


def test_reset_count_options_hold_for_the_episodes_of_that_reset_only():
    cfg = {"mode": "hard", "duration": 2}
    fast = FastMergeEnv(1, config=cfg)
    ref = gym.make(ENV_ID, config=cfg).unwrapped
    obs, info = fast.reset(seed=3, options={"n_cavs": 4, "n_hvs": 3})
    r_obs, _ = ref.reset(seed=3, options={"n_cavs": 4, "n_hvs": 3})
    assert info["n_cavs"][0] == 4 and info["n_hvs"][0] == 3 and np.array_equal(np.stack(r_obs), obs[0, :4])
    for _ in range(2):
        obs, *_ = fast.step(np.ones((1, 6), dtype=np.int64))
        ref.step((1,) * 4)
    r_obs, _ = ref.reset()  # a seedless reset draws the counts from the config again, as the autoreset does
    assert np.array_equal(np.stack(r_obs), obs[0, : len(r_obs)])


def test_any_other_shield_goes_scene_by_scene_in_the_env():
    """The generic path (here the none shield) gives ShieldWrapper's decisions on the reference env."""
    fast = FastMergeEnv(1, config={"mode": "hard"}, shield=make_shield("none"))
    fast.reset(seed=4)
    ref = ShieldWrapper(gym.make(ENV_ID, config={"mode": "hard"}), make_shield("none"))
    ref.reset(seed=4)
    for a in _random_actions(fast, 4, 6):
        n = int(fast.n_cavs[0])
        r_obs, r_reward, *_, r_info = ref.step(tuple(int(x) for x in a[0, :n]))
        obs, reward, *_, info = fast.step(a)
        assert np.array_equal(np.stack(r_obs), obs[0, :n]) and r_reward == reward[0]
        for key in ("executed", "intervened", "certified"):
            assert tuple(info["shield"][key][0, :n]) == r_info["shield"][key]


@pytest.mark.parametrize("shield", ["sem", "fcl"])
def test_bench_sim_reports_the_issues_json_layout_and_both_long_runs(shield):
    """``shieldpis bench sim --json``: ``{"reference": {"none", "sem"}, "fast": {E: {"none", "sem"}}}`` in
    env-steps/s (another shield's name in the SEM's place with ``--shield``), the speed-ups as their ratios,
    and the long runs (without a shield and with it) with their resident-set samples; the table names every
    row."""
    from shieldpis.bench_sim import bench_sim, format_sim

    figures = bench_sim(sizes=(1, 4), seconds=0.02, rounds=1, steps=64 if shield == "sem" else None, shield=shield)
    assert set(figures["reference"]) == {"none", shield} and set(figures["fast"]) == {"1", "4"}
    for e, row in figures["fast"].items():
        for kind in ("none", shield):
            assert row[kind] > 0
            assert figures["speedup"][e][kind] == row[kind] / figures["reference"][kind]
    lines = format_sim(figures)
    assert any(line.startswith("fast, E = 4") for line in lines) and shield.upper() in lines[1]
    if shield == "sem":
        for key in ("long_run", "long_run_sem"):
            run = figures[key]
            assert run["env_steps"] >= 64 and len(run["rss_bytes"]) >= 10 and run["num_envs"] == 4
        assert any(line.startswith("long run, SEM:") for line in lines)
        assert any(line.startswith("long run:") for line in lines)


def test_bench_sim_times_several_shields_side_by_side_with_their_ratios():
    """``bench sim --shield sem,fcl,qp``: every shield's figures from the same interleaved slices, and each
    one's env-steps/s over the first one's at every E (``ratios["4"]["fcl/sem"]``), in the table too."""
    from shieldpis.bench_sim import bench_sim, format_sim

    figures = bench_sim(sizes=(1, 4), seconds=0.03, rounds=1, shield=("sem", "fcl", "qp"))
    assert figures["shields"] == ["sem", "fcl", "qp"] and figures["shield"] == "sem"
    for e, row in figures["fast"].items():
        assert set(row) == {"none", "sem", "fcl", "qp"}
        assert figures["ratios"][e] == {"fcl/sem": row["fcl"] / row["sem"], "qp/sem": row["qp"] / row["sem"]}
    lines = format_sim(figures)
    assert "FCL/SEM" in lines[1] and "QP/SEM" in lines[1] and "FCL" in lines[1]
    row = next(line for line in lines if line.startswith("fast, E = 4"))
    assert row.split()[-1] == f"{figures['ratios']['4']['qp/sem']:.3f}"
    with pytest.raises(ValueError, match="shield"):
        bench_sim(sizes=(1,), seconds=0.01, rounds=1, shield=("sem", "sem"))


def test_shielded_parity_compares_the_shields_decisions_and_names_a_divergence(monkeypatch):
    """``run_shielded_parity`` (``bench parity-sim --shield sem``): ShieldWrapper on the reference env and the
    shielded fast env agree at every decision, interventions among them; a fast env whose shield keeps the
    proposals is reported divergent, the shield's decisions named."""
    from shieldpis.bench_parity import run_shielded_parity
    from shieldpis.shields import batch

    report = run_shielded_parity("hard", "homogeneous", episodes=2, seed=4, steps=30)
    assert report.identical_fraction == 1.0 and report.decisions > 0 and report.interventions > 0
    real = batch.correct_state

    def proposals_kept(shield, road, state, n_cavs, codes, *args, **kwargs):
        out = real(shield, road, state, n_cavs, codes, *args, **kwargs)
        out.actions[:] = out.proposed
        return out

    monkeypatch.setattr(batch, "correct_state", proposals_kept)
    broken = run_shielded_parity("hard", "homogeneous", episodes=2, seed=4, steps=30)
    assert broken.divergent and all("shield" in d.quantities for d in broken.divergent)
    assert broken.to_dict()["divergent"][0].startswith("episode ")
