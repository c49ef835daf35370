"""Every script in examples/ runs with --small (add a script: one line in EXAMPLES)."""

import subprocess
import sys
from pathlib import Path

import pytest

EXAMPLES_DIR = Path(__file__).resolve().parents[1] / "examples"
EXAMPLES = [
    "own_system.py",
    "gym_policy.py",
    "several_pedestrians.py",
    "vehicle2d.py",
    "sumo_crossing.py",
]


@pytest.mark.parametrize("script", EXAMPLES)
def test_example_runs_small(script):
    result = subprocess.run([sys.executable, str(EXAMPLES_DIR / script), "--small"], capture_output=True, text=True,
                            timeout=300)
    assert result.returncode == 0, f"{script} --small failed:\n{result.stdout}\n{result.stderr}"
    assert result.stdout.strip(), f"{script} --small printed nothing"
