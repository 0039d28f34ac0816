"""The soundness helpers bite on shields that report trajectories other than their prediction, and agree with
``verify``: ``assert_sound`` re-derives a result's trajectories from the scene (numpy kernel) and checks the
vehicle model's bounds, with the very function ``verify`` uses (``shieldpis.verify.motion_violations``).

Three fakers, each certifying honestly (the exact SAT certificate) on the trajectories it reports, each
caught by ``assert_sound`` alone: the frozen shield (nobody moves), a constant-velocity prediction labelled
``idm-mobil``, and trajectories shifted one sample late. ``scripts/planted_bugs.py`` plants the same three
into the SEM and runs this file."""

import copy
import json
from dataclasses import replace

import numpy as np
import pytest

from shieldpis import Scene, make_shield
from shieldpis.predict import joint_rollout, rollout_action_sets
from shieldpis.shields.base import certify_trajectories
from shieldpis.testing import _fcl_first_contact, assert_idempotent, assert_safe_input_unchanged, assert_sound
from shieldpis.verify import RERUN_TOL, motion_violations, physical_violations, rederive, verify

from .handmade import _cav, _hv, _scene
from .test_scene import EXAMPLE

N = 24  # sample intervals of the default horizon


def _busy_scene() -> Scene:
    """cav0 on the merge lane; hv0 on the main line below its desired speed (IDM accelerates it, so the
    constant-velocity prediction differs from idm-mobil) behind hv1, which it closes on."""
    return _scene([_cav(330.0, 4.0, 25.0, ["b", "c", 1], target_speed=25.0),
                   _hv("hv0", 300.0, 0.0, 20.0, ["b", "c", 0], target_speed=28.0),
                   _hv("hv1", 340.0, 0.0, 22.0, ["b", "c", 0])], {"cav0": 1})


def _scenes() -> list[Scene]:
    from pathlib import Path

    data = Path(__file__).parent / "data"
    return [Scene.from_dict(EXAMPLE), _busy_scene(),
            *(Scene.from_json(p) for p in sorted(data.glob("*_scene.json")))]


class _Faker:
    """Wraps the SEM: decides as it does, then reports ``fake(scene, result)`` as the trajectories and
    certifies honestly on them (``certify_trajectories``, the certificate every built-in shield computes)."""

    name = "faker"
    horizon, frames_per_decision = 8, 3

    def __init__(self):
        self.inner = make_shield("sem")

    def correct(self, scene, actions=None):
        result = self.inner.correct(scene, actions)
        traj = self.fake(scene, result)
        certs = certify_trajectories(scene, traj, result.safety_distance)
        return replace(result, shield=self.name, trajectories=traj, certificates=certs)


class FrozenShield(_Faker):
    """Reports trajectories in which nobody moves (every sample is sample 0)."""

    name = "frozen"

    def fake(self, scene, result):
        t = result.trajectories
        states = np.repeat(t.states[:, :1], t.n_samples, axis=1)
        crashed = np.repeat(t.crashed[:, :1], t.n_samples, axis=1)
        return replace(t, states=states, crashed=crashed)


class ConstantVelocityFaker(_Faker):
    """Predicts the HVs at constant velocity and says the prediction is ``idm-mobil``."""

    name = "cv-as-idm-mobil"

    def fake(self, scene, result):
        codes = np.array([[result.actions[c] for c in scene.cav_ids]])
        states, crashed, targets = rollout_action_sets(scene, codes, "constant-velocity")
        t = result.trajectories
        return replace(t, states=states[0], crashed=crashed[0], target_lane=targets[0])


class ShiftedFaker(_Faker):
    """Reports every vehicle's prediction one sample late (sample k holds the roll-out's sample k - 1)."""

    name = "shifted"

    def fake(self, scene, result):
        t = result.trajectories
        states = np.concatenate([t.states[:, :1], t.states[:, :-1]], axis=1)
        crashed = np.concatenate([t.crashed[:, :1], t.crashed[:, :-1]], axis=1)
        return replace(t, states=states, crashed=crashed)


FAKERS = [FrozenShield, ConstantVelocityFaker, ShiftedFaker]


@pytest.mark.parametrize("faker", FAKERS, ids=lambda f: f.name)
def test_each_faker_is_caught_by_assert_sound_alone(faker):
    scene = _busy_scene()
    result = faker().correct(scene, {"cav0": 1})
    assert result.certified  # honestly, on its own trajectories: no certificate check can object
    assert _fcl_first_contact(scene, result.trajectories.states, scene.index_of("cav0")) is None
    with pytest.raises(AssertionError, match="re-derived|moves|speed changes"):
        assert_sound(faker(), scene, {"cav0": 1})


@pytest.mark.parametrize("faker", FAKERS, ids=lambda f: f.name)
def test_each_faker_differs_from_the_re_derived_prediction(faker):
    """The re-derivation alone catches each (the bounds catch the frozen and shifted ones as well)."""
    scene = _busy_scene()
    result = faker().correct(scene, {"cav0": 1})
    redone, _ = rederive(scene, "idm-mobil", result.actions, 8, "repeat", N + 1, result.trajectories.dt)
    assert np.abs(redone - result.trajectories.states).max() > 1e3 * RERUN_TOL
    whats = [v.what for v in motion_violations(scene, result)]
    assert any("re-derived" in w for w in whats), whats


def test_a_constant_velocity_faker_is_a_plausible_motion_caught_by_the_re_derivation_only():
    scene = _busy_scene()
    result = ConstantVelocityFaker().correct(scene, {"cav0": 1})
    t = result.trajectories
    assert physical_violations(scene, t.states, t.dt, t.crashed) == []
    agents = {v.agent for v in motion_violations(scene, result)}
    assert "hv0" in agents and "cav0" not in agents  # the HVs' prediction (hv1, free at its own speed, is off
    # by rounding only: x0 + v t against the roll-out's x += v dt)


def test_the_frozen_shield_passes_the_old_checks_and_assert_idempotent():
    """What the walk-through used to accept: sample 0 right, no vehicle faster than its speed allows, no FCL
    contact, and idempotent; only the re-derivation (and the bounds: a moving vehicle must move) object."""
    scene = _busy_scene()
    shield = FrozenShield()
    result = assert_idempotent(shield, scene, {"cav0": 1})
    states = result.trajectories.states
    assert np.array_equal(states[:, 0], np.stack([scene.x, scene.y, scene.heading, scene.speed], -1))
    assert np.all(np.diff(states, axis=1) == 0)
    with pytest.raises(AssertionError):
        assert_sound(shield, scene, {"cav0": 1})


def test_a_shortened_or_relabelled_result_is_caught():
    scene = _busy_scene()
    good = make_shield("sem").correct(scene, {"cav0": 1})
    t = good.trajectories
    short = replace(good, trajectories=replace(t, states=t.states[:, :13], crashed=t.crashed[:, :13]))
    with pytest.raises(AssertionError, match="samples"):
        assert_sound(make_shield("sem"), scene, result=short)
    assert any("cannot be re-run" in v.what for v in verify(scene, short))
    half = replace(short, horizon=4)  # the result's own horizon says 4: the shield's says 8
    with pytest.raises(AssertionError, match="horizon"):
        assert_sound(make_shield("sem"), scene, result=half)
    unknown = replace(good, prediction_model="oracle")
    with pytest.raises(AssertionError, match="cannot be re-run"):
        assert_sound(None, scene, result=unknown)


# --------------------------------------------------------------------------- the real shields


SHIELDS = {"sem": {}, "fcl": {}, "fcl-continuous": {"continuous": True}, "qp": {}, "none": {},
           "sem-cv": {"prediction_model": "constant-velocity"}}


def _make(name):
    return make_shield(name.split("-")[0], **SHIELDS[name])


@pytest.mark.parametrize("name", sorted(SHIELDS))
def test_the_real_shields_pass_assert_sound_and_assert_idempotent(name):
    for k, scene in enumerate(_scenes()):
        for code in (range(5) if k < 2 else (1,)):
            proposal = {cid: code for cid in scene.cav_ids}
            assert_sound(_make(name), scene, proposal)
            assert_idempotent(_make(name), scene, proposal)
            assert_safe_input_unchanged(_make(name), scene, proposal)


@pytest.mark.parametrize("name", ["sem", "fcl", "qp", "none"])
def test_the_rest_of_the_walk_through_holds_for_the_real_shields(name):
    """closed_loop (and, for the shields that report a decision trace, assert_priority_respected) on the
    real shields: no certified CAV crashes, and the idm-mobil results predicted every step exactly."""
    from shieldpis.testing import assert_priority_respected, closed_loop

    scene = _busy_scene()
    counts = closed_loop(_make(name), scene, 6, np.random.default_rng(0))
    assert counts["steps"] == 6 and counts["certified_crashes"] == 0 and counts["mismatches"] == 0
    if name in ("sem", "fcl"):
        assert_priority_respected(_make(name), scene, {"cav0": 0})


def test_the_real_shields_pass_on_reference_env_decisions():
    import gymnasium as gym

    import shieldpis

    env = gym.make(shieldpis.ENV_ID, config={"mode": "hard", "traffic": "heterogeneous"})
    _, info = env.reset(seed=3)
    rng = np.random.default_rng(3)
    for _ in range(6):
        scene = Scene.from_highway_env(env)
        proposal = {cid: int(rng.choice(np.flatnonzero(m))) for cid, m in zip(scene.cav_ids, info["action_mask"])}
        for name in ("sem", "fcl", "qp", "none"):
            assert_sound(_make(name), scene, proposal)
        _, _, terminated, truncated, info = env.step(tuple(proposal[c] for c in scene.cav_ids))
        if terminated or truncated:
            break
    env.close()


# --------------------------------------------------------------------------- physical bounds


def _forged(scene, profile, bounds=None):
    """A qp-style result for cav0 under ``profile``, its trajectories the true roll-out of it, certified
    honestly on them: what the qp shield returned before it refused profiles outside its limits."""
    traj = joint_rollout(scene, {"cav0": 1}, accelerations={"cav0": profile})
    result = make_shield("qp").correct(scene, {"cav0": 1})
    return replace(result, accelerations={"cav0": list(profile)}, trajectories=traj,
                   certificates=certify_trajectories(scene, traj, 0.0), acceleration_bounds=bounds)


def test_a_certificate_for_a_profile_beyond_the_limits_is_rejected_by_both_checks():
    scene = Scene.from_dict(EXAMPLE)
    forged = _forged(scene, [-50.0] * N)
    assert forged.certified and forged.trajectories.states[0, :, 3].min() < -40  # reverses at -41.7 m/s
    for r in (forged, json.loads(json.dumps(forged.to_dict()))):
        whats = [v.what for v in verify(scene, r)]
        assert any(w.startswith("accelerations.cav0[0]: -50.0 m/s2 is below") for w in whats), whats
        assert any("beyond highway-env's bounds" in w for w in whats), whats
    with pytest.raises(AssertionError, match=r"accelerations\.cav0\[0\]"):
        assert_sound(None, scene, result=forged)


def test_the_qp_shield_refuses_a_profile_beyond_its_limits_and_keeps_one_within():
    scene = Scene.from_dict(EXAMPLE)
    with pytest.raises(ValueError, match=r"^accelerations\.cav0\[0\]: -50\.0 m/s2 is outside"):
        make_shield("qp").correct(scene, {"cav0": 1}, accelerations={"cav0": [-50.0] * N})
    at_limit = [-9.0] * 12 + [6.0] * 12
    result = make_shield("qp").correct(scene, {"cav0": 1}, accelerations={"cav0": at_limit})
    assert result.accelerations == {"cav0": at_limit} and result.acceleration_bounds == (-9.0, 6.0)
    assert_sound(make_shield("qp"), scene, result=result)
    assert verify(scene, result) == [] and verify(scene, json.loads(json.dumps(result.to_dict()))) == []
    wide = make_shield("qp", a_min=-12.0)  # the declared limits are the shield's own
    result = wide.correct(scene, {"cav0": 1}, accelerations={"cav0": [-11.0] * N})
    assert result.to_dict()["acceleration_bounds"] == [-12.0, 6.0]
    assert verify(scene, json.loads(json.dumps(result.to_dict()))) == []
    assert any("below the declared" in v.what for v in verify(scene, replace(result, acceleration_bounds=None)))


def test_impossible_motions_are_named():
    scene = _busy_scene()
    good = make_shield("sem").correct(scene, {"cav0": 1})
    t = good.trajectories
    i = scene.index_of("hv0")
    cases = {}
    fast = t.states.copy()
    fast[i, 5:, 3] += 2.0  # a speed jump of 30 m/s2
    cases["speed changes"] = fast
    turn = t.states.copy()
    turn[i, 5:, 2] += 0.5  # half a radian in one sample
    cases["heading turns"] = turn
    jump = t.states.copy()
    jump[i, 5:, 0] += 3.0
    cases["moves"] = jump
    sideways = t.states.copy()  # the same distance per sample, straight across the heading
    sideways[i, 1:, 0] = sideways[i, 0, 0]
    sideways[i, 1:, 1] = sideways[i, 0, 1] - np.arange(1, N + 1) * sideways[i, 0, 3] * t.dt
    cases["off its heading"] = sideways
    for what, states in cases.items():
        found = physical_violations(scene, states, t.dt, t.crashed)
        assert any(v.agent == "hv0" and what in v.what for v in found), (what, found)


def test_verify_and_assert_sound_agree_on_a_set_of_results():
    """The two call the same motion checks: on good results, fakers, forged profiles and doctored
    trajectories, assert_sound fails exactly when verify finds a violation (of the ShieldResult and of its
    JSON)."""
    scene = _busy_scene()
    results = []
    for name in sorted(SHIELDS):
        for code in range(5):
            results.append(_make(name).correct(scene, {"cav0": code}))
    results += [f().correct(scene, {"cav0": c}) for f in FAKERS for c in (1, 4)]
    results += [_forged(scene, p) for p in ([-50.0] * N, [-9.5] * N, [3.0] * N, [7.0] * N)]
    good = make_shield("sem").correct(scene, {"cav0": 1})
    t = good.trajectories
    for change in (lambda s: s.__setitem__((1, 9, 3), s[1, 9, 3] + 1e-6),
                   lambda s: s.__setitem__((0, slice(5, None), 1), s[0, 5:, 1] + 0.01)):
        states = t.states.copy()
        change(states)
        results.append(replace(good, trajectories=replace(t, states=states)))
    verdicts = []
    for r in results:
        try:
            assert_sound(None, scene, result=r)
            passed = True
        except AssertionError:
            passed = False
        found = verify(scene, r)
        assert passed == (found == []), (r.shield, passed, found)
        assert passed == (verify(scene, json.loads(json.dumps(r.to_dict()))) == [])
        verdicts.append(passed)
    assert sum(verdicts) >= 20 and len(verdicts) - sum(verdicts) >= 10  # both kinds are in the set


def test_the_docs_walk_through_catches_the_three_fakers():
    """docs/testing.md's second example (the fakers) runs as written and each is caught."""
    import re
    from pathlib import Path

    text = (Path(__file__).parents[1] / "docs" / "testing.md").read_text()
    code = re.findall(r"```python\n(.*?)```", text, re.S)[1]
    namespace: dict = {}
    exec(compile(code, "docs/testing.md", "exec"), namespace)
    caught = namespace["caught"]()
    assert caught == {"frozen": True, "constant-velocity as idm-mobil": True, "one sample late": True}


def test_a_result_checks_the_same_against_its_scene_read_back_from_json():
    """The CLI reads the scene from a file and the result from JSON: the motion checks find the same."""
    scene = Scene.from_dict(copy.deepcopy(EXAMPLE))
    result = make_shield("qp").correct(scene, {"cav0": 3})
    again = Scene.from_json(scene.to_json())
    assert motion_violations(again, json.loads(json.dumps(result.to_dict()))) == []
    frozen = FrozenShield().correct(scene, {"cav0": 3}).to_dict()
    assert motion_violations(again, frozen) == motion_violations(scene, frozen) != []
