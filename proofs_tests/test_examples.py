"""Every script in examples/ runs as a user would run it."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

EXAMPLES = sorted((Path(__file__).parent.parent / "examples").glob("*.py"))


@pytest.mark.parametrize("script", EXAMPLES, ids=[p.name for p in EXAMPLES])
def test_example_runs(script, tmp_path):
    env = {**os.environ, "SHIELDPIS_EXAMPLE_EPISODES": "2"}  # the examples run short here
    proc = subprocess.run([sys.executable, str(script)], cwd=tmp_path, capture_output=True, text=True, timeout=600,
                          env=env)
    assert proc.returncode == 0, proc.stderr


def test_quickstart_writes_a_valid_scene(tmp_path):
    subprocess.run([sys.executable, str(EXAMPLES[0].with_name("quickstart.py"))], cwd=tmp_path, check=True,
                   capture_output=True, timeout=600)
    from shieldpis import Scene

    scene = Scene.from_json(tmp_path / "scene.json")
    assert 3 <= scene.n_cavs <= 6
