"""Trainers: GAE, value normalisation, masked sampling, K-FAC, the shield contract of the batch, exact resume,
Ray vs local rollouts, the command lines, evaluation."""

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from shieldpis.shields import register_shield
from shieldpis.shields.none import NoShield
from trainers.buffer import compute_gae
from trainers.config import TrainConfig
from trainers.kfac import KFAC
from trainers.nets import Actor, ValueNorm, masked_logits, sample_masked
from trainers.rollouts import EnvSpec, LocalRollouts

ROOT = Path(__file__).resolve().parents[1]


@register_shield("always-idle-test")
class AlwaysIdle(NoShield):
    """Replaces every proposal by IDLE (a shield that always intervenes where the proposal is not IDLE)."""

    def __init__(self) -> None:
        super().__init__(rollout=False)

    def correct(self, scene, actions=None):
        r = super().correct(scene, actions)
        return dataclasses.replace(r, actions={cid: 1 for cid in r.actions})


# ------------------------------------------------------------------ GAE and value normalisation


def _gae(next_values, terminated, done, gamma=0.9, lam=0.8):
    r = np.array([1.0, 2.0, 3.0])[:, None]
    v = np.array([0.5, 1.0, 1.5])[:, None]
    return compute_gae(r, v, np.array(next_values)[:, None], np.array(terminated)[:, None],
                       np.array(done)[:, None], gamma, lam)


def test_gae_matches_hand_computed_values():
    # delta = (1.4, 2.35, 3.3); gamma * lambda = 0.72
    adv, ret = _gae([1.0, 1.5, 2.0], [0, 0, 0], [0, 0, 0])
    np.testing.assert_allclose(adv[:, 0], [1.4 + 0.72 * (2.35 + 0.72 * 3.3), 2.35 + 0.72 * 3.3, 3.3])
    np.testing.assert_allclose(ret[:, 0], adv[:, 0] + [0.5, 1.0, 1.5])


def test_gae_cuts_at_termination_and_bootstraps_truncation():
    adv, _ = _gae([1.0, 99.0, 2.0], [0, 1, 0], [0, 1, 0])  # terminated after step 1: no bootstrap
    np.testing.assert_allclose(adv[:, 0], [1.4 + 0.72 * 1.0, 1.0, 3.3])
    adv, _ = _gae([1.0, 4.0, 2.0], [0, 0, 0], [0, 1, 0])  # truncated after step 1: V(final state) = 4
    np.testing.assert_allclose(adv[:, 0], [1.4 + 0.72 * 4.6, 4.6, 3.3])


def test_value_norm_matches_hand_computed_values():
    vn = ValueNorm(beta=0.5)
    assert float(vn.normalize(torch.tensor(3.0))) == 3.0  # identity before any data
    vn.update(torch.tensor([1.0, 3.0]))  # m1 = 1, m2 = 2.5, w = 0.5 -> mu = 2, var = 5 - 4 = 1
    assert float(vn.normalize(torch.tensor(4.0))) == pytest.approx(2.0)
    vn.update(torch.tensor([5.0]))  # m1 = 3, m2 = 13.75, w = 0.75 -> mu = 4, var = 55/3 - 16 = 7/3
    assert float(vn.denormalize(torch.tensor(1.0))) == pytest.approx(4.0 + np.sqrt(7 / 3))
    z = torch.tensor([-3.0, 0.5, 10.0])
    torch.testing.assert_close(vn.normalize(vn.denormalize(z)), z)


def test_value_norm_clamps_the_variance():
    vn = ValueNorm(beta=0.5)
    vn.update(torch.tensor([2.0, 2.0]))
    assert float(vn.mean_var()[1]) == ValueNorm.VAR_MIN


# ------------------------------------------------------------------ masked sampling


@st.composite
def logits_and_masks(draw):
    n = draw(st.integers(1, 8))
    logits = draw(arrays(np.float32, (n, 5), elements=st.floats(-1e4, 1e4, width=32)))
    mask = draw(arrays(np.bool_, (n, 5)))
    mask[np.arange(n), draw(arrays(np.int64, n, elements=st.integers(0, 4)))] = True
    return logits, mask, draw(st.integers(0, 2 ** 32 - 1))


@given(logits_and_masks())
def test_masked_logits_never_sample_a_masked_action(case):
    logits, mask, seed = case
    masked = masked_logits(torch.from_numpy(logits), torch.from_numpy(mask)).numpy()
    rng = np.random.default_rng(seed)
    for _ in range(20):
        actions, logp = sample_masked(masked, rng)
        assert mask[np.arange(len(actions)), actions].all()
        expected = torch.distributions.Categorical(logits=torch.from_numpy(masked)).log_prob(torch.from_numpy(actions))
        np.testing.assert_array_equal(logp, expected.numpy())


def test_masked_actions_have_zero_probability_and_no_entropy():
    actor = Actor(4, (8,))
    avail = torch.tensor([[1, 0, 0, 0, 0], [0, 1, 1, 0, 0]], dtype=torch.float32)
    with torch.no_grad():
        _, entropy, logits = actor.evaluate(torch.randn(2, 4), avail, torch.tensor([0, 2]))
    probs = torch.softmax(logits, -1)
    assert (probs[avail == 0] == 0).all()
    assert float(entropy[0]) == pytest.approx(0.0, abs=1e-6)
    assert float(entropy[1]) <= np.log(2) + 1e-6


# ------------------------------------------------------------------ K-FAC


def _explicit_fisher(layer, net, x, targets):
    """Mean over samples of the outer products of per-sample gradients of the layer's [W, b] (column-major)."""
    rows = []
    for i in range(len(x)):
        net.zero_grad()
        torch.nn.functional.cross_entropy(net(x[i: i + 1]), targets[i: i + 1]).backward()
        g = torch.cat([layer.weight.grad, layer.bias.grad[:, None]], dim=1)
        rows.append(g.T.reshape(-1).double())  # column-major vec
    g = torch.stack(rows)
    return g.T @ g / len(x)


def _kfac_net():
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.Tanh(), torch.nn.Linear(4, 2))
    x = torch.randn(6, 3)
    targets = torch.distributions.Categorical(logits=net(x)).sample()  # actions sampled from the model
    return net, x, targets


def _capture(opt, net, x, targets):
    opt.zero_grad()
    with opt.capture():
        torch.nn.functional.cross_entropy(net(x), targets).backward()


@pytest.mark.parametrize("layer_index", [0, 2])
def test_kfac_factors_equal_the_explicit_fisher_of_a_single_sample(layer_index):
    net, x, targets = _kfac_net()
    opt = KFAC([net])
    _capture(opt, net, x[:1], targets[:1])
    k = [m for m in net if isinstance(m, torch.nn.Linear)].index(net[layer_index])
    kron = torch.kron(opt.A[k].double(), opt.G[k].double())
    torch.testing.assert_close(kron, _explicit_fisher(net[layer_index], net, x[:1], targets[:1]), rtol=1e-5,
                               atol=1e-7)


@pytest.mark.parametrize("layer_index", [0, 2])
def test_kfac_factors_are_the_means_of_the_explicit_fisher_factors(layer_index):
    net, x, targets = _kfac_net()
    opt = KFAC([net])
    _capture(opt, net, x, targets)
    layer = net[layer_index]
    k = [m for m in net if isinstance(m, torch.nn.Linear)].index(layer)
    a_list, g_list = [], []
    for i in range(len(x)):
        inputs = x[i: i + 1] if layer_index == 0 else net[1](net[0](x[i: i + 1]))
        a_list.append(torch.cat([inputs[0], torch.ones(1)]).double())
        fisher = _explicit_fisher(layer, net, x[i: i + 1], targets[i: i + 1])  # = kron(a a^T, g g^T)
        d = layer.out_features
        g_outer = fisher[-d:, -d:]  # the bias-bias block: 1 * g g^T
        g_list.append(g_outer)
    a_mean = torch.stack([torch.outer(a, a) for a in a_list]).mean(0)
    torch.testing.assert_close(opt.A[k].double(), a_mean, rtol=1e-5, atol=1e-7)
    torch.testing.assert_close(opt.G[k].double(), torch.stack(g_list).mean(0), rtol=1e-5, atol=1e-7)


def test_kfac_step_is_the_damped_kronecker_inverse():
    net, x, targets = _kfac_net()
    opt = KFAC([net], lr=0.1, momentum=0.0, kl_clip=1e9, damping=1e-2)
    _capture(opt, net, x, targets)
    opt.zero_grad()
    torch.nn.functional.cross_entropy(net(x), targets).backward()
    layers = [m for m in net if isinstance(m, torch.nn.Linear)]
    before = [torch.cat([m.weight, m.bias[:, None]], 1).detach().clone() for m in layers]
    expected = []
    for k, m in enumerate(layers):
        grad = torch.cat([m.weight.grad, m.bias.grad[:, None]], 1).double()
        f = torch.kron(opt.A[k].double(), opt.G[k].double()) + 1e-2 * torch.eye(grad.numel(), dtype=torch.float64)
        nat = torch.linalg.solve(f, grad.T.reshape(-1)).reshape(grad.shape[1], grad.shape[0]).T
        expected.append(before[k] - 0.1 * nat.float())
    opt.step()
    for k, m in enumerate(layers):
        torch.testing.assert_close(torch.cat([m.weight, m.bias[:, None]], 1).detach(), expected[k], rtol=1e-4,
                                   atol=1e-6)


def test_kfac_layernorm_diagonal_fisher_is_the_mean_squared_per_sample_gradient():
    torch.manual_seed(1)
    net = torch.nn.Sequential(torch.nn.LayerNorm(3), torch.nn.Linear(3, 2))
    with torch.no_grad():
        net[0].weight.uniform_(0.5, 1.5)
        net[0].bias.uniform_(-0.5, 0.5)
    x = torch.randn(5, 3)
    targets = torch.distributions.Categorical(logits=net(x)).sample()
    opt = KFAC([net])
    _capture(opt, net, x, targets)
    per_sample = []
    for i in range(len(x)):
        net.zero_grad()
        torch.nn.functional.cross_entropy(net(x[i: i + 1]), targets[i: i + 1]).backward()
        per_sample.append((net[0].weight.grad.clone(), net[0].bias.grad.clone()))
    f_gamma = torch.stack([g ** 2 for g, _ in per_sample]).mean(0)
    f_beta = torch.stack([b ** 2 for _, b in per_sample]).mean(0)
    torch.testing.assert_close(opt.D[0][0], f_gamma, rtol=1e-5, atol=1e-8)
    torch.testing.assert_close(opt.D[0][1], f_beta, rtol=1e-5, atol=1e-8)


def test_kfac_step_respects_the_kl_clip():
    """nu = min(1, sqrt(kl_clip / (lr^2 <nat, grad>))) scales the unclipped step lr * nat."""
    deltas = {}
    for kl_clip in (1e9, 1e-6):
        net, x, targets = _kfac_net()
        opt = KFAC([net], lr=0.25, momentum=0.0, kl_clip=kl_clip)
        _capture(opt, net, x, targets)
        opt.zero_grad()
        torch.nn.functional.cross_entropy(net(x), targets).backward()
        grads = [p.grad.clone() for p in net.parameters()]
        before = [p.detach().clone() for p in net.parameters()]
        opt.step()
        deltas[kl_clip] = [b - p.detach() for b, p in zip(before, net.parameters())]  # lr * nu * nat
    free, clipped = deltas[1e9], deltas[1e-6]
    vg = 0.25 * sum(float((d * g).sum()) for d, g in zip(free, grads))  # lr^2 <nat, grad>
    nu = (1e-6 / vg) ** 0.5
    assert nu < 1
    for f, c in zip(free, clipped):
        torch.testing.assert_close(c, nu * f, rtol=1e-4, atol=1e-7)  # float32 rounding of p - (p - d)


def test_kfac_clip_step_bounds_the_momentum_step():
    net, x, targets = _kfac_net()
    opt = KFAC([net], lr=0.25, momentum=0.9, kl_clip=1e-4)
    for _ in range(4):  # the same gradient four times: momentum alone would grow the step ~3.4x
        _capture(opt, net, x, targets)
        opt.zero_grad()
        torch.nn.functional.cross_entropy(net(x), targets).backward()
        before = {p: p.detach().clone() for p in net.parameters()}
        opt.step()
        step = {p: (before[p] - p.detach()) / 0.25 for p in net.parameters()}  # the momentum buffer
        assert 0.25 ** 2 * opt.fisher_product(step) <= 1e-4 * (1 + 1e-4)


# ------------------------------------------------------------------ the shield contract of the batch


def test_batch_stores_the_proposed_action_and_what_the_shield_executed():
    spec = EnvSpec(seed=3, shield="always-idle-test", intervention_penalty=2.0, reward_scale=1.0)
    torch.manual_seed(0)
    actor = Actor(spec.obs_dim, spec.hidden)
    b = LocalRollouts(spec, 2).collect(actor.state_dict(), 12)
    act = b["active"] > 0
    assert (b["executed"][act] == 1).all()
    np.testing.assert_array_equal(b["intervened"][act], (b["actions"][act] != 1).astype(np.float32))
    assert b["intervened"][act].any() and not b["intervened"][act].all()
    # the global reward is the same for every CAV of a step, less the penalty where the shield intervened
    r, iv = b["rewards"], b["intervened"]
    for t, e in zip(*np.nonzero(act.any(-1))):
        n = int(act[t, e].sum())
        np.testing.assert_allclose(r[t, e, :n] + 2.0 * iv[t, e, :n], r[t, e, 0] + 2.0 * iv[t, e, 0], rtol=1e-5)
    # the stored log-prob is that of the proposed action under the sampling policy
    logp, _, _ = actor.evaluate(torch.from_numpy(b["obs"][act]), torch.from_numpy(b["avail"][act]),
                                torch.from_numpy(b["actions"][act]))
    np.testing.assert_allclose(logp.detach().numpy(), b["logp"][act], rtol=1e-5, atol=1e-6)
    assert (b["avail"][act][np.arange(act.sum()), b["actions"][act]] == 1).all()


def test_the_none_shield_gives_the_unshielded_batch():
    spec = EnvSpec(seed=6, shield="off")
    weights = Actor(spec.obs_dim, spec.hidden).state_dict()
    off = LocalRollouts(spec, 2).collect(weights, 15)
    none = LocalRollouts(dataclasses.replace(spec, shield="none"), 2).collect(weights, 15)
    for k, v in off.items():
        if k != "episodes":
            np.testing.assert_array_equal(none[k], v, err_msg=k)


def test_intents_are_shared_after_the_first_decision():
    spec = EnvSpec(seed=1, shield="sem", intents=True)
    b = LocalRollouts(spec, 1).collect(Actor(spec.obs_dim, spec.hidden).state_dict(), 3)
    intents = b["obs"][..., -14:]  # INTENT_DIM = 2 neighbours x 7
    n = int(b["active"][0, 0].sum())
    assert (intents[0] == 0).all()  # nothing shared before the first correction
    if n > 1:
        assert (intents[1, 0, :n, 0] == 1).all()  # presence flag of the nearest neighbour


@pytest.mark.parametrize("shield, intents", [("off", False), ("sem", True)])
def test_fast_backend_gives_the_reference_batch_for_one_env(shield, intents):
    spec = EnvSpec(seed=2, shield=shield, intents=intents)
    torch.manual_seed(0)
    weights = Actor(spec.obs_dim, spec.hidden).state_dict()
    ref = LocalRollouts(spec, 1).collect(weights, 30)
    fast = LocalRollouts(dataclasses.replace(spec, sim="fast"), 1).collect(weights, 30)
    for k in ("actions", "executed", "active", "terminated", "truncated"):
        np.testing.assert_array_equal(fast[k], ref[k], err_msg=k)
    for k in ("obs", "share_obs", "avail", "logp", "intervened", "rewards"):
        np.testing.assert_allclose(fast[k], ref[k], rtol=1e-5, atol=1e-5, err_msg=k)


def test_fast_backend_state_restores_exactly():
    spec = EnvSpec(seed=4, shield="sem", intents=True, sim="fast")
    weights = Actor(spec.obs_dim, spec.hidden).state_dict()
    a = LocalRollouts(spec, 4)
    a.collect(weights, 5)
    state = a.get_state()
    first = a.collect(weights, 8)
    b = LocalRollouts(spec, 4)
    b.set_state(state)
    again = b.collect(weights, 8)
    for k in ("obs", "actions", "executed", "rewards", "logp"):
        np.testing.assert_array_equal(again[k], first[k], err_msg=k)


# ------------------------------------------------------------------ runs: resume, algorithms, CLI


def _tiny(out, **kw) -> TrainConfig:
    base = dict(algo="mappo-pis", out=str(out), n_envs=2, n_steps=8, steps=16, checkpoint_every=1,
                progress=False, ppo_epochs=2, hidden=[16, 16], seed=5)
    base.update(kw)
    return TrainConfig(**base)


def _params(run) -> dict:
    from trainers.train import load_checkpoint

    state = load_checkpoint(run)["learner"]
    return {f"{net}.{k}": v for net in ("actor", "critic") for k, v in state[net].items()} | {
        f"vn.{k}": v for k, v in state["value_norm"].items()}


def test_resume_from_a_checkpoint_continues_bit_identically(tmp_path):
    from trainers.train import Trainer

    straight = Trainer(_tiny(tmp_path / "a", steps=32))  # 2 updates of 2 envs x 8 decisions
    hist_a = straight.run()
    straight.close()
    first = Trainer(_tiny(tmp_path / "b", steps=16))  # interrupted after the first update
    first.run()
    first.close()
    resumed = Trainer(_tiny(tmp_path / "b", steps=32, resume=True))
    assert resumed.global_step == 16 and resumed.update_idx == 1
    hist_b = resumed.run()
    resumed.close()
    pa, pb = _params(tmp_path / "a"), _params(tmp_path / "b")
    assert pa.keys() == pb.keys()
    for k in pa:
        assert torch.equal(pa[k], pb[k]), k
    for k in ("policy_loss", "value_loss", "approx_kl", "intervention_rate", "step_reward"):
        assert hist_a[-1][k] == hist_b[-1][k], k


@pytest.mark.parametrize("algo", ["mappo", "maa2c", "maacktr"])
def test_every_algorithm_trains_and_checkpoints(tmp_path, algo):
    from trainers.train import Trainer, checkpoints

    t = Trainer(_tiny(tmp_path, algo=algo, shield="off", intents=False, steps=32))
    hist = t.run()
    t.close()
    assert len(hist) == 2 and all(np.isfinite(h["policy_loss"]) and np.isfinite(h["value_loss"]) for h in hist)
    assert checkpoints(tmp_path) and (tmp_path / "config.json").is_file() and any((tmp_path / "tb").iterdir())
    assert json.loads((tmp_path / "config.json").read_text())["algo"] == algo


def test_init_from_continues_the_full_learner_state_in_another_mode(tmp_path):
    from trainers.train import Trainer, load_checkpoint

    src = Trainer(_tiny(tmp_path / "easy", algo="mappo", shield="off", intents=False))
    src.run()
    src.close()
    dst = Trainer(_tiny(tmp_path / "hard", algo="mappo", shield="off", intents=False, mode="hard",
                        init_from=str(tmp_path / "easy")))
    saved = load_checkpoint(tmp_path / "easy")["learner"]
    now = dst.learner.state_dict()
    for net in ("actor", "critic", "value_norm"):
        for k, v in saved[net].items():
            assert torch.equal(now[net][k], v), (net, k)
    assert now["optims"]["critic"]["state"]  # the critic's optimiser moments came along
    dst.close()


@pytest.mark.parametrize("argv, field", [
    (["--mode", "medium"], "mode"),
    (["--steps", "0"], "steps"),
    (["--shield", "nope"], "shield"),
    (["--algo", "dqn"], "algo"),
    (["--steps", "many"], "--steps"),
    (["--bogus"], "--bogus"),
])
def test_train_cli_rejects_bad_arguments_in_one_line(argv, field, capsys, tmp_path):
    from trainers.train import main

    try:
        rc = main(argv + ["--out", str(tmp_path / "r")])
    except SystemExit as e:
        rc = e.code
    err = capsys.readouterr().err
    assert rc == 2
    assert err.count("\n") == 1 and field in err and "Traceback" not in err


def test_train_cli_exits_2_without_a_traceback_in_a_subprocess(tmp_path):
    p = subprocess.run([sys.executable, "-m", "trainers.train", "--resume", "--out", str(tmp_path / "none")],
                       capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert p.returncode == 2 and p.stderr.count("\n") == 1 and "Traceback" not in p.stderr
    p = subprocess.run([sys.executable, "-m", "trainers.evaluate", str(tmp_path / "none")],
                       capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert p.returncode == 2 and p.stderr.count("\n") == 1 and "Traceback" not in p.stderr


def test_evaluate_writes_the_table_and_the_plots(tmp_path):
    from trainers.evaluate import MACRO_DISCARD, evaluate
    from trainers.train import Trainer

    t = Trainer(_tiny(tmp_path))
    t.run()
    t.close()
    results = evaluate(tmp_path, episodes=2, macro_steps=MACRO_DISCARD + 5)
    assert len(results) == 4 and all(r["episodes"] == 2 for r in results.values())
    table = (tmp_path / "eval" / "results.md").read_text()
    assert table.count("\n") == 6 and "shield sem, deterministic" in table and "no shield, stochastic" in table
    for png in ("pet_box.png", "tms_contour.png"):
        assert (tmp_path / "eval" / png).read_bytes()[:4] == b"\x89PNG"
    data = json.loads((tmp_path / "eval" / "results.json").read_text())
    assert data["seeds"] == [0, 20] and len(data["tms"]) == 6


def test_true_pet_of_a_hand_made_merge():
    from trainers.evaluate import pet_true

    # vehicle 0 (5 m long) leaves the merge lane at decision 2, at x = 100; vehicle 1 follows on the main line
    main, merge = ("b", "c", 0), ("b", "c", 1)
    xs0 = [96.0, 98.0, 100.0, 102.0, 104.0, 106.0]  # its rear (x - 2.5) passes 100 between decisions 3 and 4
    xs1 = [80.0, 82.0, 84.0, 86.0, 88.0, 90.0]  # too slow: its front never reaches 100
    trace = [[(xs0[k], 4.0 if k < 2 else 0.0, merge if k < 2 else main), (xs1[k], 0.0, main)] for k in range(6)]
    assert pet_true(trace, [5.0, 5.0]) == []  # the follower never reaches x = 100: no sample
    xs1 = [80.0, 85.0, 90.0, 95.0, 100.0, 105.0]  # its front (x + 2.5) reaches 100 between decisions 3 and 4
    trace = [[(xs0[k], 4.0 if k < 2 else 0.0, merge if k < 2 else main), (xs1[k], 0.0, main)] for k in range(6)]
    t_leave = 0.2 * (3 + 0.5 / 2)  # rear of 0: 99.5 at decision 3, 101.5 at decision 4 (0.2 s per decision)
    t_arrive = 0.2 * (3 + 2.5 / 5)  # front of 1: 97.5 at decision 3, 102.5 at decision 4
    assert pet_true(trace, [5.0, 5.0]) == [pytest.approx(max(t_arrive - t_leave, 0.0))]


# ------------------------------------------------------------------ Ray


@pytest.mark.slow
def test_ray_backend_gives_the_same_batch_as_the_local_one():
    from trainers.rollouts import RayRollouts

    spec = EnvSpec(seed=11, shield="sem", intents=True)
    torch.manual_seed(0)
    weights = Actor(spec.obs_dim, spec.hidden).state_dict()
    local = LocalRollouts(spec, 3).collect(weights, 6)
    remote = RayRollouts(spec, 3, n_workers=2)
    try:
        batch = remote.collect(weights, 6)
        states = remote.get_state()
    finally:
        remote.close()
        import ray

        ray.shutdown()
    assert len(states) == 3
    for k, v in local.items():
        if k == "episodes":
            assert batch[k] == v
        else:
            np.testing.assert_array_equal(batch[k], v, err_msg=k)


@pytest.mark.slow
def test_fast_sim_on_ray_gives_the_same_batch_as_locally_with_the_same_worker_count():
    """On the fast simulator the scenes are batched per worker (one SEM, one tie-noise stream per batch); the
    local backend batches them the same way, so the same seed and worker count give the same batch, and a
    local run continues exactly from a Ray run's state."""
    from trainers.rollouts import RayRollouts

    spec = EnvSpec(seed=12, shield="sem", intents=True, sim="fast")
    torch.manual_seed(0)
    weights = Actor(spec.obs_dim, spec.hidden).state_dict()
    local = LocalRollouts(spec, 6, groups=2).collect(weights, 10)
    remote = RayRollouts(spec, 6, n_workers=2)
    try:
        batch = remote.collect(weights, 10)
        states = remote.get_state()
        remote_next = remote.collect(weights, 4)
    finally:
        remote.close()
        import ray

        ray.shutdown()
    assert len(states) == 2
    for k, v in local.items():
        if k == "episodes":
            assert batch[k] == v
        else:
            np.testing.assert_array_equal(batch[k], v, err_msg=k)
    resumed = LocalRollouts(spec, 6, groups=2)
    resumed.set_state(states)
    local_next = resumed.collect(weights, 4)
    for k in ("obs", "actions", "executed", "rewards", "logp"):
        np.testing.assert_array_equal(local_next[k], remote_next[k], err_msg=k)
