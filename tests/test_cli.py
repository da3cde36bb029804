"""The command line: versions, help, perf output, exit codes."""

import json
import subprocess
import sys

from uavid3d.cli import main


def run(*args):
    return subprocess.run([sys.executable, "-m", "uavid3d", *args], capture_output=True, text=True)


def test_version_lists_dependencies():
    r = run("--version")
    assert r.returncode == 0
    names = {line.split()[0] for line in r.stdout.splitlines()}
    assert {"uavid3d", "numpy", "pycolmap", "rasterio", "pyproj", "laspy"} <= names


def test_no_command_prints_help_and_exits_2(capsys):
    assert main([]) == 2
    assert "usage" in capsys.readouterr().out


def test_perf_json_projector():
    r = run("perf", "projector", "--json", "--repeat", "3")
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout)["projector"]
    assert res["points"] == 221_000
    assert res["projector_ms"] > 0 and res["numpy_baseline_ms"] > 0
    assert res["identical_to_baseline_float64"] is True


def test_perf_unknown_benchmark_is_bad_input():
    r = run("perf", "no-such-thing")
    assert r.returncode == 2
    assert "unknown benchmark" in r.stderr
