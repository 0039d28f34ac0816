"""The reproduction grid (trainers.reproduce), periodic evaluation, shipped policies and the demo that plays them."""

import json
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

import shieldpis  # noqa: F401  (registers the env)
from shieldpis.wrappers import ShieldWrapper
from trainers.config import TrainConfig
from trainers.reproduce import Layout, manifest, select, status

ROOT = Path(__file__).resolve().parents[1]


# ------------------------------------------------------------------ the manifest


def test_the_manifest_is_the_papers_grid():
    runs = manifest()
    names = [r.name for r in runs]
    assert len(names) == len(set(names))
    by_group = {g: [r for r in runs if r.group == g] for g in ("table1", "table2", "ablation", "curriculum")}
    assert len(by_group["table1"]) == 4 * 2 * 3 and len(by_group["table2"]) == 2 * 2 * 3
    assert len(by_group["ablation"]) == 2 * 2 * 3 and len(by_group["curriculum"]) == 1
    assert {r.algo for r in by_group["table1"]} == {"mappo-pis", "mappo", "maacktr", "maa2c"}
    assert {r.traffic for r in by_group["table2"]} == {"heterogeneous"}
    assert {r.seed for r in runs} == {0, 1000, 2024}
    index = {r.name: r for r in runs}
    for r in runs:
        if r.mode == "easy":
            assert r.init_from is None
        elif r.group != "curriculum":  # hard by curriculum: from the easy run of the same algorithm and seed
            parent = index[r.init_from]
            assert names.index(parent.name) < names.index(r.name)
            assert (parent.algo, parent.traffic, parent.seed, parent.options, parent.mode) == \
                (r.algo, r.traffic, r.seed, r.options, "easy")
    scratch = by_group["curriculum"][0]
    assert (scratch.mode, scratch.init_from, scratch.seed, scratch.algo) == ("hard", None, 0, "mappo-pis")
    assert {tuple(sorted(r.options.items())) for r in by_group["ablation"]} == {(("intents", False),),
                                                                              (("shield", "off"),)}
    for r in runs:  # every run's command line is a valid training config
        from trainers.config import parse_args

        cfg, _ = parse_args(r.train_args(2_000_000, Path("/tmp/x"), Path("/tmp/p") if r.init_from else None))
        cfg.resolved()
        assert cfg.steps == 2_000_000 and cfg.eval_every == 200 and cfg.eval_episodes == 3


def test_only_selects_runs_by_pattern_and_names_a_pattern_that_matches_none():
    runs = manifest()
    assert [r.name for r in select(runs, "t1-mappo-pis-*-s0")] == ["t1-mappo-pis-easy-s0", "t1-mappo-pis-hard-s0"]
    assert len(select(runs, "t2-*,curr-*")) == 13
    with pytest.raises(ValueError, match="only: no run matches"):
        select(runs, "nothing-*")


def test_reproduce_cli_refuses_bad_options_in_one_line(tmp_path):
    for argv, field in ((["--steps", "0"], "steps"), (["--only", "zzz"], "only"), (["--n-envs", "0"], "n-envs"),
                        (["--only", "t1-mappo-pis-hard-s0"], "only")):
        p = subprocess.run([sys.executable, "-m", "trainers.reproduce", "--root", str(tmp_path), *argv],
                           capture_output=True, text=True, cwd=ROOT)
        assert p.returncode == 2, (argv, p.stderr)
        assert p.stderr.startswith(f"reproduce: error: {field}") and len(p.stderr.strip().splitlines()) == 1


# ------------------------------------------------------------------ a tiny grid end to end


def test_a_tiny_grid_trains_tests_ships_and_resumes_with_its_curriculum(tmp_path):
    from trainers.reproduce import main
    from trainers.train import load_run_config

    argv = ["--root", str(tmp_path), "--only", "t1-mappo-pis-*-s0", "--steps", "100", "--n-envs", "2",
            "--n-steps", "25", "--test-episodes", "1"]
    assert main(argv) == 0
    layout = Layout.at(tmp_path)
    easy, hard = (layout.results / n for n in ("t1-mappo-pis-easy-s0", "t1-mappo-pis-hard-s0"))
    for d in (easy, hard):
        info = json.loads((d / "run.json").read_text())
        assert info["steps"] == 100 and info["test"]["episodes"] == 1
        assert info["test_condition"] == "shield sem, deterministic"
        assert (d / "eval.json").is_file() and (d / "metrics.jsonl").is_file()
    assert (easy / "learner.pt").is_file() and not (hard / "learner.pt").exists()
    hard_cfg = load_run_config(layout.runs / "t1-mappo-pis-hard-s0")
    assert hard_cfg.mode == "hard" and Path(hard_cfg.init_from) == easy
    # the hard run started from the easy run's networks: its first update's input is the easy actor
    shipped = {n: np.load(layout.policies / n / "actor.npz") for n in ("t1-mappo-pis-easy-s0", "t1-mappo-pis-hard-s0")}
    easy_actor = torch.load(easy / "learner.pt", weights_only=False)["learner"]["actor"]
    assert all(np.array_equal(shipped["t1-mappo-pis-easy-s0"][k], easy_actor[k].numpy()) for k in easy_actor)
    text = status(layout, select(manifest(), "t1-mappo-pis-*-s0"), 100)
    assert text.splitlines()[-1].startswith("2 done, 0 running, 0 left of 2")
    before = (hard / "run.json").read_text()
    assert main(argv) == 0  # done runs are skipped
    assert (hard / "run.json").read_text() == before
    full = status(layout, manifest(), 100)
    assert full.splitlines()[-1].startswith(f"2 done, 0 running, {len(manifest()) - 2} left")
    from trainers.report import write_report

    report = write_report(layout, tmp_path / "reproduction.md", tmp_path / "img")
    assert f"**2 of {len(manifest())} runs are done**" in report
    row = next(line for line in report.splitlines() if line.startswith("| MAPPO-PIS | hard |"))
    hard_info = json.loads((hard / "run.json").read_text())
    assert f"{hard_info['test']['reward_mean']:.2f} (1)" in row and "33.27 / 0.01 / 21.61" in row


# ------------------------------------------------------------------ periodic evaluation


def _tiny(out, **kw) -> TrainConfig:
    base = dict(algo="mappo-pis", out=str(out), n_envs=2, n_steps=8, steps=32, checkpoint_every=1, progress=False,
                ppo_epochs=2, hidden=[16, 16], seed=5, sim="fast", eval_every=1, eval_episodes=2)
    base.update(kw)
    return TrainConfig(**base)


def test_periodic_evaluation_writes_the_curve_and_a_resumed_run_writes_the_same(tmp_path):
    from trainers.train import CURVE_FILE, Trainer, read_jsonl

    t = Trainer(_tiny(tmp_path / "a", steps=400, n_steps=50))
    t.run()
    t.close()
    curve = read_jsonl(tmp_path / "a" / CURVE_FILE)
    assert curve, "no evaluation row"
    assert {"global_step", "episodes", "reward", "crash_episodes", "speed", "intervention_rate"} <= set(curve[0])
    first = Trainer(_tiny(tmp_path / "b", steps=200, n_steps=50))
    first.run()
    first.close()
    resumed = Trainer(_tiny(tmp_path / "b", steps=400, n_steps=50, resume=True))
    resumed.run()
    resumed.close()
    assert read_jsonl(tmp_path / "b" / CURVE_FILE) == curve


def test_eval_options_are_checked():
    with pytest.raises(ValueError, match="eval_every"):
        _tiny("x", eval_every=-1).resolved()
    with pytest.raises(ValueError, match="eval_episodes"):
        _tiny("x", eval_episodes=0).resolved()


# ------------------------------------------------------------------ shipped policies


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """A tiny trained MAPPO-PIS run exported as a policy folder."""
    from trainers.policy import export_policy
    from trainers.train import Trainer

    d = tmp_path_factory.mktemp("policy")
    t = Trainer(_tiny(d / "run", steps=16, eval_every=0, sim="reference", hidden=[32, 32]))
    t.run()
    t.close()
    return export_policy(d / "run", d / "pol", label="tiny")


def test_the_numpy_actor_equals_the_torch_actor(exported):
    from shieldpis.policy import load as load_np
    from trainers.policy import load as load_torch

    a, b = load_np(exported), load_torch(exported)
    rng = np.random.default_rng(0)
    x = rng.normal(size=(500, a.meta["obs_dim"])).astype(np.float32) * 3
    avail = (rng.random((500, 5)) < 0.7).astype(np.float32)
    avail[:, 1] = 1
    la, lb = a.logits(x, avail), b.logits(x, avail)
    np.testing.assert_allclose(la, lb, rtol=1e-5, atol=1e-5)
    gap = np.sort(lb, -1)[:, -1] - np.sort(lb, -1)[:, -2]
    clear = gap > 1e-4
    assert (la.argmax(-1)[clear] == lb.argmax(-1)[clear]).all()


def test_a_policy_sees_from_obs_and_info_exactly_what_the_trained_actor_saw(exported):
    """The policy's input, built from reset/step's obs and info alone, equals the trainers' encoding of the
    env and the shield's result at every decision of an episode (intents included)."""
    from shieldpis.policy import load
    from trainers.rollouts import Encoder, EnvSpec

    policy = load(exported)
    assert policy.needs_intents
    spec = EnvSpec(mode="hard", intents=True, hidden=(32, 32))
    encode = Encoder(spec)
    env = ShieldWrapper(gym.make("shieldpis/Merge-v0", config={"mode": "hard"}), "sem")
    obs, info = env.reset(seed=4)
    result = None
    for _ in range(12):
        x, avail, n = policy.features(obs, info)
        np.testing.assert_array_equal(x, encode(env, obs, result)["obs"])
        np.testing.assert_array_equal(avail[:n], info["action_mask"])
        obs, _, terminated, truncated, info = env.step(policy(obs, info))
        result = env.last_result
        if terminated or truncated:
            break
    assert result is not None and np.any(x[:, -14:] != 0)  # intents were observed


def test_policy_errors_name_the_field(exported, tmp_path):
    from shieldpis.policy import load

    with pytest.raises(ValueError, match="policy: no shipped policy named 'nope'"):
        load("nope", root=tmp_path)
    policy = load(exported)
    with pytest.raises(ValueError, match="obs: 7 CAVs"):
        policy(tuple(np.zeros((5, 5)) for _ in range(7)), {})
    with pytest.raises(ValueError, match="obs: each CAV"):
        policy((np.zeros(3),), {})


def test_every_shipped_policy_loads_and_plays_the_reference_env():
    from shieldpis.policy import available, load

    names = available()
    if not names:
        pytest.skip("no shipped policies in policies/ yet")
    for name in names:
        policy = load(name)
        env = ShieldWrapper(gym.make("shieldpis/Merge-v0", config=policy.env_config), "sem")
        obs, info = env.reset(seed=0)
        for _ in range(3):
            actions = policy(obs, info)
            assert len(actions) == len(obs) and all(0 <= a < 5 for a in actions)
            obs, _, terminated, truncated, info = env.step(actions)
            if terminated or truncated:
                break


# ------------------------------------------------------------------ the demo


def test_demo_writes_the_gif_the_plot_and_the_table(tmp_path, exported):
    out = tmp_path / "demo"
    p = subprocess.run([sys.executable, "-m", "shieldpis.cli", "demo", "--policy", str(exported), "--episodes", "1",
                        "--traffic", "homogeneous", "--shield", "none", "--shield", "sem", "--workers", "1",
                        "--out", str(out), "--no-progress"], capture_output=True, text=True, cwd=ROOT)
    assert p.returncode == 0, p.stderr
    assert "trained" in p.stdout and "hard/homogeneous" in p.stdout
    from PIL import Image

    gif = Image.open(out / "episode.gif")
    assert gif.n_frames >= 2 and gif.size == (1100, 160)
    assert Image.open(out / "compare.png").size[0] > 400
    assert "sem" in (out / "table.txt").read_text()


@pytest.mark.parametrize("argv,field", [(["--policy", "no-such-policy"], "policy"),
                                        (["--policy", "random", "--out", "/proc/x/y"], "out")])
def test_demo_refuses_a_bad_policy_or_folder_in_one_line(argv, field):
    p = subprocess.run([sys.executable, "-m", "shieldpis.cli", "demo", *argv], capture_output=True, text=True,
                       cwd=ROOT)
    assert p.returncode == 2 and field in p.stderr and len(p.stderr.strip().splitlines()) == 1, p.stderr


# ------------------------------------------------------------------ correctors compared in training


def test_the_corrector_grid_reuses_the_paper_runs_and_cross_evaluates(tmp_path):
    from trainers.compare_shields import cross_evaluate, report
    from trainers.reproduce import corrector_manifest, corrector_of
    from trainers.reproduce import main as reproduce_main
    from trainers.train import load_run_config

    runs = corrector_manifest()
    assert len(runs) == 5 * 2 * 3 and len({r.name for r in runs}) == len(runs)
    assert {corrector_of(r) for r in runs} == {"none", "sem", "sem-1m", "fcl", "qp"}
    assert {r.name for r in runs if corrector_of(r) == "sem"} <= {r.name for r in manifest()}
    assert reproduce_main(["--grid", "correctors", "--root", str(tmp_path), "--only", "cs-sem-1m-easy-s0",
                           "--steps", "50", "--n-envs", "2", "--n-steps", "25", "--test-episodes", "1"]) == 0
    layout = Layout.at(tmp_path)
    cfg = load_run_config(layout.results / "cs-sem-1m-easy-s0")
    assert (cfg.shield, cfg.safety_distance) == ("sem", 1.0)
    assert cross_evaluate(layout, runs, episodes=1, correctors=("none", "sem-1m")) == 2
    cell = json.loads((layout.results / "cs-sem-1m-easy-s0" / "cross" / "sem-1m.json").read_text())
    assert (cell["trained_with"], cell["evaluated_with"], cell["episodes"]) == ("sem-1m", "sem-1m", 1)
    assert cross_evaluate(layout, runs, episodes=1, correctors=("none", "sem-1m")) == 0  # resumes: nothing left
    text = report(layout, tmp_path / "docs" / "correctors.md", tmp_path / "docs" / "img")
    assert "| sem-1m | easy |" in text and "1 / 3 |" in text
    assert (tmp_path / "docs" / "img" / "correctors-cross-easy.png").is_file()


def test_evaluate_takes_a_shipped_policy_as_well_as_a_run(exported, tmp_path, monkeypatch):
    from trainers.evaluate import evaluate

    monkeypatch.chdir(tmp_path)
    results = evaluate(str(exported), episodes=1, macro=False)
    assert set(results) == {"shield sem, deterministic", "shield sem, stochastic", "no shield, deterministic",
                            "no shield, stochastic"}
    assert (tmp_path / "runs" / "eval" / exported.name / "results.md").is_file()
    with pytest.raises(ValueError, match="neither a run folder"):
        evaluate(str(tmp_path / "nothing"), episodes=1, macro=False)
