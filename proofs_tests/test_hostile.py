"""Hostile input: every path a user hands us (scene and result files, options, environment variables, output
paths, plugins) is refused before any work starts, with exit 2 and one line naming the field; never a
crash, a traceback or a hang, and nothing written on error. One test per defect found, each failing before
its fix; then the registry's plugin rules, and a short run of the fuzz target (``make fuzz`` runs it for
minutes)."""

import copy
import json
import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from shieldpis import Scene, SceneError, make_shield
from shieldpis.cli import main
from shieldpis.scene import MAX_CAVS, MAX_VEHICLES
from shieldpis.verify import verify

from .test_scene import EXAMPLE

ROOT = Path(__file__).resolve().parents[1]
SHIELDPIS = str(Path(sys.executable).with_name("shieldpis"))


def run(*args, env=None, timeout=120, cwd=None):
    """The real entry point in a process of its own (a segfault or a hang cannot take pytest with it)."""
    full_env = {**os.environ, **(env or {})}
    proc = subprocess.run([SHIELDPIS, *args], capture_output=True, text=True, timeout=timeout, env=full_env,
                          cwd=cwd)
    return proc.returncode, proc.stdout, proc.stderr


def one_line_error(rc, out, err, field):
    lines = err.strip().splitlines()
    assert rc == 2, (rc, err)
    assert len(lines) == 1 and lines[0].startswith(f"shieldpis: error: {field}"), err
    assert out == ""
    return lines[0]


@pytest.fixture
def scene_file(tmp_path):
    path = tmp_path / "scene.json"
    path.write_text(json.dumps(EXAMPLE))
    return path


@pytest.fixture
def result_file(tmp_path, scene_file):
    scene = Scene.from_json(scene_file)
    path = tmp_path / "result.json"
    path.write_text(json.dumps(make_shield("sem").correct(scene, scene.actions).to_dict()))
    return path


# ------------------------------------------------------------------------------------ crashes


def test_verify_of_a_result_with_a_coordinate_of_1e160_answers_instead_of_crashing(tmp_path, scene_file,
                                                                                   result_file):
    """python-fcl's AABB tree segfaults on coordinates near 1e154 and above: they are checked before it."""
    result = json.loads(result_file.read_text())
    result["trajectories"]["hv0"][3][0] = 1e160
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(result))
    rc, out, err = run("verify", str(scene_file), str(bad))
    assert rc == 1 and err == "", (rc, err)  # a violation found, not a signal (-11 / 139)
    violations = json.loads(out)["violations"]
    assert violations[0]["agent"] == "hv0" and violations[0]["sample"] == 3 and "leaves" in violations[0]["what"]


def test_verify_api_reports_a_trajectory_beyond_the_kernels_range_before_calling_them(scene_file, result_file):
    scene = Scene.from_json(scene_file)
    result = json.loads(result_file.read_text())
    result["trajectories"]["cav0"][1][1] = -1e200
    for kernel in ("fcl", "sat"):
        (v,) = verify(scene, result, kernel=kernel)
        assert (v.agent, v.sample) == ("cav0", 1)


# ------------------------------------------------------------------------------------ exit 2, not exit 1


def test_an_integer_of_5000_digits_is_refused_in_one_line(tmp_path):
    path = tmp_path / "scene.json"
    path.write_text(json.dumps(EXAMPLE).replace('"speed": 25.0', '"speed": ' + "9" * 5000))
    line = one_line_error(*run("validate", str(path)), "vehicles[0].speed")  # named by its field
    assert "5000 digits" in line
    assert len(line) < 300


def test_a_huge_python_integer_is_refused_naming_its_field():
    d = copy.deepcopy(EXAMPLE)
    d["vehicles"][0]["speed"] = 10**5000
    with pytest.raises(SceneError) as err:
        Scene.from_dict(d)
    assert err.value.field == "vehicles[0].speed" and "digits" in str(err.value)
    d = copy.deepcopy(EXAMPLE)
    d["actions"]["cav0"] = -(10**5000)
    with pytest.raises(SceneError, match=r"actions\.cav0"):
        Scene.from_dict(d)


@pytest.mark.parametrize("content, words", [
    (b"\x00\xff\xfe" * 10, "binary"),
    (b"[" * 100000 + b"]" * 100000, "nested too deeply"),
    (b"[]", "must be a shieldpis.result/1 object"),
    (json.dumps({"a": 1}).encode("utf-16"), "UTF-16"),
])
def test_verify_refuses_an_unreadable_result_in_one_line(tmp_path, scene_file, content, words):
    path = tmp_path / "result.json"
    path.write_bytes(content)
    assert words in one_line_error(*run("verify", str(scene_file), str(path)), "result")


def test_verify_api_refuses_a_result_that_is_not_an_object(scene_file):
    with pytest.raises(ValueError, match="result: must be a shieldpis.result/1 object"):
        verify(Scene.from_json(scene_file), [])


def test_a_bogus_shieldpis_kernel_is_refused_naming_the_variable(scene_file):
    line = one_line_error(*run("certify", str(scene_file), env={"SHIELDPIS_KERNEL": "bogus"}), "SHIELDPIS_KERNEL")
    assert "'bogus'" in line and "numpy" in line


def test_output_into_a_closed_pipe_ends_quietly(scene_file):
    """``shieldpis certify ... | head -1``: the reader goes away; the command ends without a word."""
    proc = subprocess.Popen([SHIELDPIS, "certify", str(scene_file)], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    proc.stdout.close()  # before it writes: every write meets a broken pipe
    err = proc.stderr.read()
    assert proc.wait(timeout=120) == 141 and err == b""


@pytest.mark.parametrize("key", ["length", "width"])
def test_a_vehicle_too_small_for_the_bicycle_model_is_refused_naming_the_field(key, tmp_path):
    """Found by make fuzz: a 5e-324 m long vehicle passed as positive, and the SEM then failed inside numpy
    on the NaN states of its roll-out (internal error). Boxes are at least 0.1 m."""
    d = copy.deepcopy(EXAMPLE)
    d["vehicles"][1][key] = 5e-324
    path = tmp_path / "scene.json"
    path.write_text(json.dumps(d))
    assert "[0.1, 50.0]" in one_line_error(*run("certify", str(path)), f"vehicles[1].{key}")
    d["vehicles"][1][key] = 0.1
    scene = Scene.from_dict(d)
    assert make_shield("sem").correct(scene, scene.actions).actions


# ------------------------------------------------------------------------------------ encodings and file kinds


@pytest.mark.parametrize("encode, words", [
    (lambda t: b"\x00\x01\x02\xff" + t.encode(), "binary file"),
    (lambda t: t.encode("utf-16"), "UTF-16"),
    (lambda t: t.encode("utf-16-be"), "UTF-16 (big-endian) text without a byte-order mark"),
    (lambda t: t.encode("utf-32-le"), "UTF-32 (little-endian) text without a byte-order mark"),
    (lambda t: t.encode("utf-32"), "UTF-32"),
    (lambda t: t.replace("cav0", "cav\u00e90").encode("latin-1"), "Latin-1"),
])
def test_a_scene_in_another_encoding_is_refused_naming_it(tmp_path, encode, words):
    path = tmp_path / "scene.json"
    path.write_bytes(encode(json.dumps(EXAMPLE)))
    with pytest.raises(SceneError) as err:
        Scene.from_json(path)
    assert err.value.field == "scene" and words in str(err.value) and "not a file name" not in str(err.value)
    assert words in one_line_error(*run("validate", str(path)), "scene")


def test_a_utf8_scene_with_a_byte_order_mark_is_read(tmp_path):
    path = tmp_path / "scene.json"
    path.write_bytes(b"\xef\xbb\xbf" + json.dumps(EXAMPLE).encode())
    assert Scene.from_json(path) == Scene.from_dict(EXAMPLE)
    assert Scene.from_json("\ufeff" + json.dumps(EXAMPLE)) == Scene.from_dict(EXAMPLE)
    rc, out, err = run("validate", str(path))
    assert rc == 0 and json.loads(out)["valid"], err


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="no FIFOs on this system")
def test_a_fifo_given_as_the_scene_is_refused_without_blocking(tmp_path):
    fifo = tmp_path / "scene.json"
    os.mkfifo(fifo)
    start = time.monotonic()
    line = one_line_error(*run("validate", str(fifo), timeout=60), "scene")
    assert "FIFO" in line and time.monotonic() - start < 60
    with pytest.raises(SceneError, match="FIFO"):
        Scene.from_json(fifo)  # in-process too: it would block forever on open() before the fix


@pytest.mark.parametrize("path, words", [("/dev/zero", "character device"), ("/dev/null", "character device"),
                                         (".", "folder")])
def test_a_device_or_a_folder_given_as_the_scene_is_refused(path, words, tmp_path):
    if not os.path.exists(path):
        pytest.skip(f"no {path} here")
    assert words in one_line_error(*run("validate", path, timeout=60, cwd=tmp_path), "scene")


def test_an_oversized_file_is_refused_before_it_is_read(tmp_path, monkeypatch):
    from shieldpis import _validate

    monkeypatch.setattr(_validate, "MAX_FILE_BYTES", 100)
    path = tmp_path / "scene.json"
    path.write_text(json.dumps(EXAMPLE))
    with pytest.raises(SceneError, match="at most 100"):
        Scene.from_json(path)


# ------------------------------------------------------------------------------------ compare, scene -o


@pytest.mark.parametrize("plot, words", [("x.json", ".json"), ("x.txt", ".txt"), ("plot", "no suffix"),
                                         ("folder", "folder"), ("missing/x.png", "no folder")])
def test_compare_checks_its_plot_path_before_any_episode_runs(tmp_path, plot, words):
    (tmp_path / "folder").mkdir()
    start = time.monotonic()
    line = one_line_error(*run("compare", "--episodes", "1000", "--plot", plot, cwd=tmp_path, timeout=60), "plot")
    assert words in line
    assert time.monotonic() - start < 60  # 1000 episodes take many minutes: none ran
    assert sorted(p.name for p in tmp_path.iterdir()) == ["folder"]  # nothing written


def test_compare_with_an_unknown_shield_exits_2(tmp_path):
    line = one_line_error(*run("compare", "--episodes", "1000", "--shield", "bogus", timeout=60), "shield")
    assert "'bogus'" in line


def test_scene_output_into_a_folder_is_refused_before_the_env_runs(tmp_path):
    assert "folder" in one_line_error(*run("scene", "-o", str(tmp_path)), "output")
    assert list(tmp_path.iterdir()) == []


# ------------------------------------------------------------------------------------ scene size limits


def queue(n_cavs: int, n_hvs: int) -> dict:
    vehicles = [{"id": f"v{i}", "kind": "cav" if i < n_cavs else "hv", "x": 10.0 + 7.0 * i, "y": 0.0,
                 "heading": 0.0, "speed": 20.0, "lane": ["a", "b", 0]} for i in range(n_cavs + n_hvs)]
    return {"schema": "shieldpis.scene/1", "road": "paper-merge", "vehicles": vehicles}


def test_500_queued_cavs_are_refused_at_once_with_the_limit_and_the_reason(tmp_path):
    path = tmp_path / "scene.json"
    path.write_text(json.dumps(queue(500, 0)))
    start = time.monotonic()
    line = one_line_error(*run("certify", "--shield", "sem", str(path), timeout=100), "vehicles")
    assert f"500 vehicles; a scene holds at most {MAX_VEHICLES}" in line and "grows" in line
    assert time.monotonic() - start < 30


def test_one_cav_more_than_the_limit_is_refused_naming_the_limit():
    Scene.from_dict(queue(MAX_CAVS, 0))
    with pytest.raises(SceneError, match=f"{MAX_CAVS + 1} CAVs; a scene holds at most {MAX_CAVS}"):
        Scene.from_dict(queue(MAX_CAVS + 1, 0))
    Scene.from_dict(queue(1, MAX_VEHICLES - 1))
    with pytest.raises(SceneError, match=f"{MAX_VEHICLES + 1} vehicles; a scene holds at most {MAX_VEHICLES}"):
        Scene.from_dict(queue(1, MAX_VEHICLES))


def test_half_a_million_vehicles_are_refused_quickly_not_by_running_out_of_memory(tmp_path):
    start = time.monotonic()
    with pytest.raises(SceneError, match="500000 vehicles"):
        Scene.from_dict(queue(0, 500_000))
    path = tmp_path / "scene.json"
    path.write_text(json.dumps(queue(0, 200_000), separators=(",", ":")))
    assert "200000 vehicles" in one_line_error(*run("validate", str(path), timeout=100), "vehicles")
    assert time.monotonic() - start < 60


def test_a_scene_built_in_python_is_held_to_the_same_limits():
    scene = Scene.from_dict(queue(2, 0))
    fields = {name: getattr(scene, name) for name in scene.__dataclass_fields__}
    n = MAX_VEHICLES + 1
    big = {name: np.resize(value, n) for name, value in fields.items() if isinstance(value, np.ndarray)}
    with pytest.raises(SceneError, match=f"{n} vehicles"):
        Scene(**{**fields, **big, "ids": tuple(f"v{i}" for i in range(n)), "actions": {}})


# ------------------------------------------------------------------------------------ plugins and the registry

PLUGIN = textwrap.dedent("""
    from shieldpis import register_shield
    from shieldpis.shields.none import NoShield


    @register_shield("passthrough-test")
    class Passthrough(NoShield):
        pass
""")
ENTRY_POINT_MODULE = textwrap.dedent("""
    from shieldpis.shields.none import NoShield


    class EntryPointShield(NoShield):
        pass
""")


@pytest.fixture
def registry():
    """The shield registry, restored after the test."""
    from shieldpis.shields import base

    base.registered_shields()
    before = dict(base._REGISTRY)
    yield base
    base._REGISTRY.clear()
    base._REGISTRY.update(before)


def test_a_shield_registered_in_python_is_named_by_the_cli_of_that_process(registry, scene_file, capsys):
    from shieldpis.shields.none import NoShield

    registry.register_shield("in-process-test")(type("InProcess", (NoShield,), {}))
    assert main(["certify", "--shield", "in-process-test", str(scene_file)]) == 0
    assert json.loads(capsys.readouterr().out)["shield"] == "in-process-test"


def test_registering_the_same_class_again_is_a_no_op(registry):
    from shieldpis.shields.none import NoShield

    cls = type("Twice", (NoShield,), {})
    assert registry.register_shield("twice-test")(cls) is cls
    assert registry.register_shield("twice-test")(cls) is cls
    assert make_shield("twice-test").__class__ is cls


def test_a_notebook_cell_run_again_registers_its_new_class_without_error(registry):
    from shieldpis.shields.none import NoShield

    def cell():  # each run of the cell makes a new class of the same module and qualified name
        @registry.register_shield("cell-test")
        class CellShield(NoShield):
            pass

        return CellShield

    first, second = cell(), cell()
    assert first is not second
    assert make_shield("cell-test").__class__ is second


def test_a_different_class_under_a_taken_name_is_refused_naming_both(registry):
    from shieldpis.shields.none import NoShield

    registry.register_shield("taken-test")(type("First", (NoShield,), {}))
    with pytest.raises(ValueError) as err:
        registry.register_shield("taken-test")(type("Second", (NoShield,), {}))
    message = str(err.value)
    assert "'taken-test'" in message and "First" in message and "Second" in message
    with pytest.raises(ValueError, match=r"shieldpis\.shields\.sem\..*proofs_tests\.test_hostile\.Other"):
        registry.register_shield("sem")(type("Other", (NoShield,), {}))


def test_plugin_option_imports_a_module_whose_shields_the_cli_then_names(tmp_path, scene_file):
    (tmp_path / "my_test_plugin.py").write_text(PLUGIN)
    env = {"PYTHONPATH": str(tmp_path)}
    for args in (["--plugin", "my_test_plugin", "certify", "--shield", "passthrough-test", str(scene_file)],
                 ["certify", "--plugin", "my_test_plugin", "--shield", "passthrough-test", str(scene_file)]):
        rc, out, err = run(*args, env=env)
        assert rc == 0 and json.loads(out)["shield"] == "passthrough-test", err
    one_line_error(*run("certify", "--shield", "passthrough-test", str(scene_file), env=env), "shield")
    rc, out, err = run("--plugin", "my_test_plugin", "certify", "--shield", "passthrough-test", str(scene_file),
                       cwd=tmp_path)  # a module in the current folder, as `python -m` finds it
    assert rc == 0 and json.loads(out)["shield"] == "passthrough-test", err


@pytest.mark.parametrize("module, words", [("no_such_module_here", "No module named"), ("1abc", "not a module name"),
                                           ("broken_test_plugin", "ZeroDivisionError")])
def test_a_plugin_that_cannot_be_imported_is_refused_in_one_line(tmp_path, scene_file, module, words):
    (tmp_path / "broken_test_plugin.py").write_text("1 / 0\n")
    line = one_line_error(*run("--plugin", module, "certify", str(scene_file), env={"PYTHONPATH": str(tmp_path)}),
                          "plugin")
    assert words in line


def _install_entry_points(folder: Path) -> None:
    """A distribution on ``folder`` (to be put on PYTHONPATH) with two ``shieldpis.shields`` entry points, one
    of them broken: what ``pip install`` of a plugin package leaves in site-packages."""
    (folder / "ep_test_shields.py").write_text(ENTRY_POINT_MODULE)
    info = folder / "shieldpis_test_plugin-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: shieldpis-test-plugin\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text("[shieldpis.shields]\nep-test = ep_test_shields:EntryPointShield\n"
                                           "broken-test = ep_missing_module:Nope\n")


def test_shields_of_the_entry_point_group_are_found_without_any_option(tmp_path, scene_file):
    _install_entry_points(tmp_path)
    env = {"PYTHONPATH": str(tmp_path)}
    rc, out, err = run("certify", "--shield", "ep-test", str(scene_file), env=env)
    assert rc == 0 and json.loads(out)["shield"] == "ep-test", err
    rc, out, err = run("certify", "--shield", "sem", str(scene_file), env=env)  # a broken plugin harms no other
    assert rc == 0, err
    line = one_line_error(*run("certify", "--shield", "broken-test", str(scene_file), env=env), "shield")
    assert "did not load" in line and "ep_missing_module" in line


# ------------------------------------------------------------------------------------ the fuzz target, briefly


def test_a_short_fuzz_run_finds_no_crash_hang_traceback_or_bad_message():
    """``make fuzz`` for a few seconds (``scripts/fuzz.py``; ten minutes of it: docs/guarantees.md)."""
    proc = subprocess.run([sys.executable, str(ROOT / "scripts" / "fuzz.py"), "--seconds", "8", "--seed", "1",
                           "--json"], capture_output=True, text=True, timeout=300)
    report = json.loads(proc.stdout)
    assert report["inputs"] > 0
    assert {k: report["outcomes"][k] for k in ("bad-message", "internal-error", "traceback", "crash", "hang")} == \
        dict.fromkeys(("bad-message", "internal-error", "traceback", "crash", "hang"), 0), report
    assert proc.returncode == 0, proc.stderr
