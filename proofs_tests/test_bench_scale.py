"""``shieldpis bench scale``: its road and traffic, its figures, and its command line."""

import json
import subprocess
import sys

import numpy as np

from shieldpis import bench


def test_the_scale_scene_is_the_issues_road_and_traffic():
    scene = bench.scale_scene(30, 0)
    assert scene.n_cavs == 30 and scene.n_vehicles == 60
    assert scene.road.n_lanes == 4 and float(scene.road.length.max()) == 6000.0
    assert np.all((22 <= scene.speed) & (scene.speed <= 28))
    for lane in range(4):  # 30 m apart per lane, +-2 m
        xs = np.sort(scene.x[scene.lane == lane])
        assert np.all(np.abs(np.diff(xs) - 30.0) <= 4.0)
    assert set(scene.actions) == set(scene.cav_ids)
    assert bench.scale_scene(1000, 0).meta["road_length"] > 15000  # 2000 vehicles 30 m apart need more road


def test_bench_scale_reports_medians_p99_and_the_growth_exponent():
    figures = bench.bench_scale(sizes=(2, 4), scenes=1, repeats=2, shields=("none", "sem"))
    for name in ("none", "sem"):
        by_n = figures["shields"][name]["by_n"]
        assert set(by_n) == {"2", "4"} and all(s["runs"] == 2 and s["p99_ms"] >= s["median_ms"] > 0
                                               for s in by_n.values())
        assert isinstance(figures["shields"][name]["exponent"], float)
    lines = bench.format_scale(figures)
    assert lines[0].startswith("shieldpis bench scale") and "exponent" in lines[1]
    json.dumps(figures)


def test_bench_scale_skips_a_shield_past_the_time_limit_and_says_why():
    figures = bench.bench_scale(sizes=(2, 40), scenes=1, shields=("sem",), max_seconds=1e-6)
    assert "40" not in figures["shields"]["sem"]["by_n"] and "at N = 2" in figures["skipped"]["sem"]


def test_the_command_refuses_an_unknown_shield_in_one_line():
    run = subprocess.run([sys.executable, "-m", "shieldpis.cli", "bench", "scale", "--n", "2", "--shield", "nope"],
                         capture_output=True, text=True)
    assert run.returncode == 2 and run.stdout == "" and len(run.stderr.strip().splitlines()) == 1
