"""The proof suite: the soundness property and its companions on every registered shield, closed-loop
episodes driven by the prediction model itself, fallback honesty, and fuzzed bad input to the parser and CLI.

Every property runs on every shield in the registry (``none``, ``sem`` and whatever else is built in), so a
new shield is covered by registering it. Examples per property: the Hypothesis profile (``ci`` in
``make test``, ``thorough`` with 10,000 in ``make proofs``).
"""

import contextlib
import io
import itertools
import json

import numpy as np
import pytest
from hypothesis import event, given, settings
from hypothesis import strategies as st

from proofs_tests.conftest import at_least, scale
from shieldpis import Scene, make_shield
from shieldpis._validate import SceneError
from shieldpis.cli import main
from shieldpis.intent import available_actions
from shieldpis.shields.base import registered_shields
from shieldpis.testing import (
    any_scenes,
    assert_idempotent,
    assert_priority_respected,
    assert_safe_input_unchanged,
    assert_sound,
    closed_loop,
    dense_scenes,
    invalid_scene_dicts,
    proposals,
)

SHIELDS = registered_shields()


@pytest.mark.parametrize("name", SHIELDS)
@settings(max_examples=at_least(40), deadline=None)
@given(scene=any_scenes(), data=st.data())
def test_certified_means_no_overlap_by_an_independent_kernel(name, scene, data):
    assert_sound(make_shield(name), scene, data.draw(proposals(scene)))


@pytest.mark.parametrize("name", ["sem", "fcl"])
@settings(max_examples=at_least(40), deadline=None)
@given(scene=st.one_of(any_scenes(), dense_scenes(max_cavs=4, max_hvs=6)), data=st.data())
def test_certified_means_no_overlap_under_constant_velocity_too(name, scene, data):
    """The same property with HVs predicted at constant velocity: that model has no crash rule, so the
    geometric check alone (every sample, every other vehicle and obstacle, any lane) stands behind a
    certificate; under idm-mobil the simulator's anticipating crash rule would mask a gap in it."""
    assert_sound(make_shield(name, prediction_model="constant-velocity"), scene, data.draw(proposals(scene)))


@pytest.mark.parametrize("name", SHIELDS)
@settings(max_examples=at_least(30), deadline=None)
@given(scene=any_scenes(max_cavs=3, max_hvs=4), data=st.data())
def test_correcting_a_certified_correction_changes_nothing(name, scene, data):
    result = assert_idempotent(make_shield(name), scene, data.draw(proposals(scene)))
    event(f"certified: {result.certified}")


@pytest.mark.parametrize("name", SHIELDS)
@settings(max_examples=at_least(30), deadline=None)
@given(scene=any_scenes(max_cavs=3, max_hvs=4), data=st.data())
def test_a_safe_proposal_is_kept(name, scene, data):
    result = assert_safe_input_unchanged(make_shield(name), scene, data.draw(proposals(scene)))
    event(f"proposal safe: {result is not None}")


@pytest.mark.parametrize("name", [n for n in SHIELDS if n != "none"])
@settings(max_examples=at_least(30), deadline=None)
@given(scene=any_scenes(), data=st.data())
def test_decided_cavs_are_never_changed_by_lower_priority_ones(name, scene, data):
    result = make_shield(name).correct(scene, data.draw(proposals(scene)))
    event(f"reports a decision trace: {'trace' in result.extra}")
    if "trace" not in result.extra or scene.n_cavs < 2:
        return  # a shield without a priority trace (qp re-solves in passes) has nothing to check here
    assert_priority_respected(make_shield(name), scene, scene.actions | dict(result.proposed))


@pytest.mark.parametrize("name", SHIELDS)
@settings(max_examples=at_least(30), deadline=None)
@given(scene=dense_scenes(), data=st.data())
def test_near_touching_boxes_at_the_merge_end(name, scene, data):
    """Queues with gaps of exactly 0 and within rounding of 0: certificates stay sound, and a CAV whose box
    touches another at sample 0 is never certified."""
    result = assert_sound(make_shield(name), scene, data.draw(proposals(scene)))
    first = result.trajectories.states[:, :1]
    from shieldpis.testing import _fcl_first_contact

    for i, cid in zip(scene.cav_indices, scene.cav_ids):
        if _fcl_first_contact(scene, first, i) is not None:
            assert not result.certificates[cid].certified


# ----------------------------------------------------------------------------- fallback honesty


@pytest.mark.parametrize("name", [n for n in SHIELDS if n != "none"])
@settings(max_examples=at_least(40), deadline=None)
@given(scene=any_scenes(max_cavs=4, max_hvs=5), data=st.data())
def test_an_uncertified_cav_had_no_certifiable_action(name, scene, data):
    """Whenever a CAV is left uncertified, trying every available action of that CAV with the other CAVs'
    final actions fixed finds none that certifies it while keeping every CAV the result certified certified;
    or the result names the reason (its first conflict is at sample 0 or it is already crashed, which no
    action can change)."""
    shield = make_shield(name)
    result = shield.correct(scene, data.draw(proposals(scene)))
    certified = {cid for cid, cert in result.certificates.items() if cert.certified}
    mask = available_actions(scene)
    for c, cid in enumerate(scene.cav_ids):
        cert = result.certificates[cid]
        if cert.certified:
            continue
        assert cert.reason, f"{cid} is uncertified without a reason"
        if cert.first_conflict is not None and cert.first_conflict[0] == 0:
            continue  # a conflict in the scene itself: no action of any CAV removes it
        for a in np.flatnonzero(mask[c]):
            if a == result.actions[cid]:
                continue
            # the shield's own judgement of the trial: kept as proposed and certified, by its own check
            trial = shield.correct(scene, {**result.actions, cid: int(a)})
            kept = trial.actions == {**result.actions, cid: int(a)}
            better = kept and trial.certificates[cid].certified and all(
                trial.certificates[o].certified for o in certified)
            assert not better, (f"{cid} was left uncertified ({cert.reason}; fallback {cert.fallback}) but "
                                f"action {a} certifies it and keeps {sorted(certified)} certified")


# ----------------------------------------------------------------------------------- closed loop


@pytest.mark.parametrize("name", SHIELDS)
def test_closed_loop_no_certified_step_ends_in_a_crash(name):
    """Thousands of seeded steps per shield, HVs moving exactly by the prediction model (our models drive
    the simulation): a CAV certified at a decision is never crashed after the step, and the result's own
    prediction of the step is what happens."""
    import gymnasium as gym

    import shieldpis

    shield = make_shield(name)
    rng = np.random.default_rng(0)
    episodes, decisions = scale(50, 500, 2), scale(40, 40, 15)
    totals = {}
    for seed in range(episodes):
        env = gym.make(shieldpis.ENV_ID, config={"mode": ("easy", "hard")[seed % 2]})
        env.reset(seed=seed)
        scene = Scene.from_highway_env(env)
        env.close()
        for key, value in closed_loop(shield, scene, decisions, rng).items():
            totals[key] = totals.get(key, 0) + value
    assert totals["steps"] == episodes * decisions
    assert totals["certified_crashes"] == 0, totals
    assert totals["mismatches"] == 0, totals
    if name != "none":
        assert totals["certified"] > 0.5 * totals["steps"], totals  # the loop exercises certificates


def test_the_closed_loop_check_bites():
    """A shield that certifies without checking is caught crashing in the closed loop."""
    import gymnasium as gym

    import shieldpis
    from proofs_tests.test_shields import _LyingShield

    rng = np.random.default_rng(1)
    caught = 0
    for seed in range(10):
        env = gym.make(shieldpis.ENV_ID, config={"mode": "hard"})
        env.reset(seed=seed)
        scene = Scene.from_highway_env(env)
        env.close()
        caught += closed_loop(_LyingShield(), scene, 40, rng)["certified_crashes"]
    assert caught > 0


# ------------------------------------------------------------------------------------- bad input


@settings(max_examples=at_least(200), deadline=None)
@given(invalid_scene_dicts())
def test_invalid_scenes_are_refused_naming_the_field(case):
    d, field = case
    with pytest.raises(SceneError) as err:
        Scene.from_dict(d)
    named = err.value.field
    assert named == field or named.startswith((field + "[", field + ".")), (named, field)  # or an element of it
    assert "\n" not in str(err.value)


def _run_cli(argv):
    """``main(argv)`` with stdout and stderr captured: (exit status, stdout, stderr)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            rc = main(argv)
        except SystemExit as stop:  # argparse's own exits: 2 for its errors, 0 for --help
            rc = stop.code
    return rc, out.getvalue(), err.getvalue()


@pytest.mark.parametrize("command", ["validate", "certify"])
@settings(max_examples=at_least(40), deadline=None)
@given(case=invalid_scene_dicts())
def test_the_cli_answers_bad_scenes_with_exit_2_and_one_line(command, case, tmp_path_factory):
    d, field = case
    path = tmp_path_factory.mktemp("bad") / "scene.json"
    path.write_text(json.dumps(d, allow_nan=True, default=str))
    args = [command, str(path)] if command == "validate" else [command, "--shield", "sem", str(path)]
    rc, out, err = _run_cli(args)
    lines = err.strip().splitlines()
    assert rc == 2 and out == "" and len(lines) == 1, (rc, out, err)
    named = lines[0].removeprefix("shieldpis: error: ").split(": ")[0]
    assert named == field or named.startswith((field + "[", field + ".")), (field, lines[0])


COMMAND_WORDS = ["demo", "scene", "validate", "certify", "bench", "--shield", "sem", "none", "--mode", "hard",
                 "--config", "--seed", "-3", "nan", "{}", '{"horizon": 0}', "[1]", "/nonexistent.json", "--out",
                 "--help"]


@settings(max_examples=at_least(60), deadline=None)
@given(st.sampled_from(["validate", "certify", "scene"]),
       st.lists(st.one_of(st.sampled_from(COMMAND_WORDS), st.text(max_size=8)), max_size=5))
def test_arbitrary_command_lines_give_a_result_or_a_one_line_error(command, rest):
    """Whatever the arguments, the CLI exits 0 or 2 and never raises; on 2 it prints one line on stderr.
    (The quick commands; ``demo`` and ``bench`` would run episodes. ``--out`` is dropped: no stray files.)"""
    argv = [command, *(w for w in rest if w != "--out")]
    rc, out, err = _run_cli(argv)
    assert rc in (0, 2), (argv, rc, err)
    if rc == 2:
        assert len(err.strip().splitlines()) == 1, (argv, err)


_DOC_RUNS = itertools.count()


def test_the_walk_through_in_docs_testing_runs():
    """docs/testing.md's example of testing a user-written shield runs as written."""
    import re
    from pathlib import Path

    text = (Path(__file__).parents[1] / "docs" / "testing.md").read_text()
    name = f"always-slower-doc-{next(_DOC_RUNS)}"  # a fresh name each run: the registry refuses a second class
    code = re.findall(r"```python\n(.*?)```", text, re.S)[0].replace('"always-slower"', f'"{name}"')
    namespace: dict = {}
    exec(compile(code, "docs/testing.md", "exec"), namespace)
    namespace["test_sound"]()
    namespace["test_idempotent"]()
