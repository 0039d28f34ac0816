"""The ``shieldpis`` command: help, scene files in and out, bad input as one line and exit 2."""

import copy
import json
import subprocess
import sys
from pathlib import Path

import pytest

from shieldpis import Scene
from shieldpis.cli import main

from .test_scene import BAD, EXAMPLE, _mutated

SHIELDPIS = [str(Path(sys.executable).with_name("shieldpis"))]


def run(*args):
    proc = subprocess.run(SHIELDPIS + list(args), capture_output=True, text=True, timeout=300)
    return proc.returncode, proc.stdout, proc.stderr


def test_help_lists_the_commands():
    rc, out, err = run("--help")
    assert rc == 0 and not err
    for command in ("demo", "scene", "validate"):
        assert command in out


def test_validate_accepts_a_good_scene(tmp_path, capsys):
    path = tmp_path / "scene.json"
    path.write_text(json.dumps(EXAMPLE))
    assert main(["validate", str(path)]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary == {"valid": True, "road": "paper-merge", "cavs": ["cav0"], "hvs": ["hv0"],
                       "actions": {"cav0": 0}}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_scene_exits_2_with_one_line_naming_the_field(tmp_path, capsys, case):
    path_, value, delete, field = BAD[case]
    path = tmp_path / "scene.json"
    path.write_text(json.dumps(_mutated(path_, value, delete)))
    assert main(["validate", str(path)]) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and f"{field}:" in lines[0]
    assert captured.out == ""


def test_bad_input_through_the_real_entry_point(tmp_path):
    bad = copy.deepcopy(EXAMPLE)
    bad["vehicles"][0]["speed"] = float("nan")
    path = tmp_path / "nan.json"
    path.write_text(json.dumps(bad))  # json writes NaN, which scene files refuse
    for args in (["validate", str(path)], ["validate", str(tmp_path / "missing.json")],
                 ["demo", "--episodes", "-3"], ["scene", "--mode", "medium"], ["nonsense"],
                 ["bench", "sim", "--shield", "none"], ["bench", "sim", "--shield", "sem,sem"],
                 ["bench", "sim", "--shield", "sem,none"],
                 ["bench", "sim", "--shield", "nope"], ["bench", "parity-sim", "--shield", "nope"]):
        rc, out, err = run(*args)
        assert rc == 2, args
        assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, (args, err)


def test_scene_command_writes_the_reset_scene(tmp_path):
    out = tmp_path / "scene.json"
    rc, _, err = run("scene", "--mode", "hard", "--seed", "3", "-o", str(out))
    assert rc == 0, err
    scene = Scene.from_json(out)
    assert 3 <= scene.n_cavs <= 6 and 3 <= scene.n_vehicles - scene.n_cavs <= 6
    assert scene.road.name == "paper-merge"
    assert scene.meta == {"env": "shieldpis/Merge-v0", "mode": "hard", "traffic": "homogeneous", "seed": 3}
    # the same seed writes the same file
    again = tmp_path / "again.json"
    assert run("scene", "--mode", "hard", "--seed", "3", "-o", str(again))[0] == 0
    assert again.read_text() == out.read_text()


def test_scene_command_to_stdout_is_a_valid_scene(capsys):
    assert main(["scene", "--mode", "easy", "--seed", "0"]) == 0
    scene = Scene.from_json(capsys.readouterr().out)
    assert 1 <= scene.n_cavs <= 3


def test_demo_prints_its_table(capsys):
    assert main(["demo", "--policy", "random", "--episodes", "2", "--seed", "1", "--traffic", "homogeneous",
                 "--shield", "none", "--shield", "sem", "--workers", "1", "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "collision rate" in out and "mean CAV speed" in out and "steps/s" in out
    rows = [line.split() for line in out.strip().splitlines()[-2:]]
    assert [r[2] for r in rows] == ["none", "sem"]
    for row in rows:
        assert row[0] == "hard/homogeneous" and row[3] == "2"
        assert 0.0 <= float(row[5]) <= 1.0 and 0.0 < float(row[6]) <= 40.0
    assert 0.0 <= float(rows[1][7]) <= 1.0 and rows[0][7] == "-"


def test_certify_prints_a_result(tmp_path, capsys):
    path = tmp_path / "scene.json"
    path.write_text(json.dumps(EXAMPLE))
    assert main(["certify", "--shield", "sem", str(path)]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["schema"] == "shieldpis.result/1" and result["shield"] == "sem"
    assert set(result["actions"]) == {"cav0"} and isinstance(result["certified"], bool)
    assert main(["certify", "--shield", "none", "--compact", str(path)]) == 0
    out = capsys.readouterr().out
    assert len(out.strip().splitlines()) == 1 and json.loads(out)["certified"] is False


@pytest.mark.parametrize("args, field", [
    (["--shield", "telepathy"], "shield:"),
    (["--config", '{"horizon": 0}'], "horizon:"),
    (["--config", '{"horizn": 8}'], "horizn:"),
    (["--config", "[1]"], "config:"),
    (["--config", "{nope"], "config:"),
])
def test_certify_bad_config_exits_2(tmp_path, capsys, args, field):
    path = tmp_path / "scene.json"
    path.write_text(json.dumps(EXAMPLE))
    assert main(["certify", *args, str(path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and field in err[0]


@pytest.mark.parametrize("case", ["NaN", "unknown lane", "action above 4", "duplicate id"])
def test_certify_bad_scene_exits_2(tmp_path, case):
    path_, value, delete, field = BAD[case]
    path = tmp_path / "scene.json"
    path.write_text(json.dumps(_mutated(path_, value, delete)))
    rc, out, err = run("certify", "--shield", "sem", str(path))
    assert rc == 2 and out == "" and len(err.strip().splitlines()) == 1 and field in err
