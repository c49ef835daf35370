"""Smoke test of ``benchmarks/run.py --quick``: every figure is produced with a finite value.

No timed assertions: the quick sizes say nothing about speed.
"""

import json
import math
import subprocess
import sys
from pathlib import Path

RUN = Path(__file__).resolve().parents[1] / "benchmarks" / "run.py"

FIGURES = {
    "closed_loop_throughput", "mlp_forward_throughput", "mlp_forward_peak_share", "closed_loop_throughput_serial",
    "qp_closed_loop_speedup", "qp_filter_speedup", "qp_control_max_abs_diff",
    "training_wall_time", "training_wall_time_batch1024", "training_wall_time_2threads",
    "reproduce_full_wall_time", "reproduce_full_peak_memory",
    "scaling_exponent", "scaling_exponent_large", "scaling_peak_memory",
    *(f"social_force_step_{m}_n{n}" for m in ("paper", "released") for n in (1, 3, 9)),
    *(f"path_filter_step_n{n}" for n in (1, 3, 9)),
    *(f"latency_{k}_N{n}" for n in (1, 3, 9) for k in ("cbf", "path")),
}
FIELDS = {"name", "value", "unit", "compared_to", "ratio", "target", "met"}


def test_quick_benchmarks_produce_every_figure(tmp_path):
    out = tmp_path / "bench.json"
    proc = subprocess.run([sys.executable, str(RUN), "--quick", "--out", str(out)], capture_output=True, text=True,
                          timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    printed = [json.loads(line) for line in proc.stdout.splitlines() if line.strip()]
    doc = json.loads(out.read_text())
    assert doc["quick"] is True and doc["errors"] == []
    assert [f["name"] for f in printed] == [f["name"] for f in doc["figures"]]
    by_name = {f["name"]: f for f in doc["figures"]}
    assert set(by_name) == FIGURES
    for name, fig in by_name.items():
        assert FIELDS <= set(fig), name
        assert isinstance(fig["value"], float) and math.isfinite(fig["value"]), (name, fig["value"])
        assert fig["met"] in (True, False, None), name
        if fig["ratio"] is not None:
            assert math.isfinite(fig["ratio"]), name
    assert by_name["closed_loop_throughput"]["workers"] == 2
    assert by_name["closed_loop_throughput"]["threads_per_worker"] == 1
    # the compiled kernels give the numbers the numpy code before them gave (absent: no git history to load it
    # from): the path filter's answers to the last bit, the social-force steps to 1e-11 (sqrt for hypot)
    assert all(by_name[f"path_filter_step_n{n}"].get("identical") in (True, None) for n in (1, 3, 9))
    assert all(by_name[f"social_force_step_paper_n{n}"].get("max_relative_difference", 0.0) <= 1e-11
               for n in (1, 3, 9))


def test_unknown_group_is_rejected(tmp_path):
    proc = subprocess.run([sys.executable, str(RUN), "--only", "nope", "--out", str(tmp_path / "x.json")],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert "unknown group(s) ['nope'] in --only; choose from throughput" in proc.stderr
