"""A run killed with SIGKILL and restarted with the same command gives the uninterrupted results."""

import json
import os
import signal
import subprocess
import sys
import time

from sparc._io import read_checked
from sparc.simulation import SHARD_VERSION

ARGS = ["reproduce", "--episodes", "3000", "--train-trajectories", "60", "--epochs", "2", "--no-figures",
        "--quiet", "--workers", "1"]


def _command(out):
    return [sys.executable, "-m", "sparc.cli", *ARGS, "--out", str(out)]


def _results(out):
    doc = json.loads((out / "results.json").read_text())
    doc.pop("timings_s")
    doc.pop("sha256")  # it covers the wall times
    return doc


def test_kill_and_resume_gives_identical_results(tmp_path):
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    killed = tmp_path / "killed"
    proc = subprocess.Popen(_command(killed), env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline and proc.poll() is None:
        if len(list(killed.glob("shards/*/shard-*.bin"))) >= 3:
            break
        time.sleep(0.05)
    assert proc.poll() is None, "the run finished before it could be killed"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not (killed / "results.json").exists()
    shards = list(killed.glob("shards/*/shard-*.bin"))
    for path in shards:  # atomic writes: every shard file there is whole
        read_checked(path, "shard", SHARD_VERSION)

    subprocess.run(_command(killed), env=env, check=True, stdout=subprocess.DEVNULL)
    # the restart loaded the shards the killed run wrote: one shard directory per controller
    # (a controller fingerprint that differed between processes would have started new ones)
    assert len(list(killed.glob("shards/*"))) == len(_results(killed)["controllers"])
    fresh = tmp_path / "fresh"
    subprocess.run(_command(fresh), env=env, check=True, stdout=subprocess.DEVNULL)
    assert _results(killed) == _results(fresh)
    assert len(shards) >= 3
