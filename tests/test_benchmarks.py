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
    "qp_closed_loop_speedup", "qp_filter_speedup", "qp_filter_speedup_replayed", "qp_control_max_abs_diff",
    "training_wall_time", "training_wall_time_batch1024", "training_wall_time_2threads",
    "reproduce_full_wall_time", "reproduce_full_peak_memory",
    "scaling_exponent", "scaling_exponent_large", "scaling_peak_memory",
    *(f"social_force_step_{m}_n{n}" for m in ("paper", "released") for n in (1, 3, 9)),
    *(f"path_filter_step_n{n}" for n in (1, 3, 9)),
    *(f"latency_{k}_N{n}" for n in (1, 3, 9) for k in ("cbf", "path")),
    *(f"crowd_latency_{k}_{n}" for k in ("cbf", "path") for n in ("N1", "N10", "N30", "N100", "ratio_100_10")),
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
    assert all(by_name[f"path_filter_step_n{n}"].get("h_max_ulp", 0.0) <= 3 for n in (1, 3, 9))
    assert all(by_name[f"social_force_step_paper_n{n}"].get("max_relative_difference", 0.0) <= 1e-11
               for n in (1, 3, 9))


def test_unknown_group_is_rejected(tmp_path):
    proc = subprocess.run([sys.executable, str(RUN), "--only", "nope", "--out", str(tmp_path / "x.json")],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert "unknown group(s) ['nope'] in --only; choose from throughput" in proc.stderr


def test_authors_reproduced_reads_the_readme_table_and_tests_each_cell(tmp_path):
    """The checker of a rerun against the README: its parse of the README's authors' table, a run
    equal to it (z = 0 everywhere), and one whose rate moved by sampling-size amounts or by far."""
    sys.path.insert(0, str(RUN.parent))
    import authors_reproduced as check

    readme = check.readme_table((RUN.parents[1] / "README.md").read_text())
    assert {n for _, n in readme} == {1, 3, 5, 7, 9} and {m for m, _ in readme} == {"paper", "released"}
    assert all(set(row) == set(check.COLUMNS) for row in readme.values())
    assert check.z_statistic(2.70, 2_700, 100_000, 100_000) == 0.0           # equal to two decimals
    assert check.z_statistic(2.70, 2_704, 100_000, 100_000) == 0.0           # 2.704 % rounds to 2.70
    near, far = check.z_statistic(2.70, 2_760, 100_000, 100_000), check.z_statistic(2.70, 3_500, 100_000, 100_000)
    assert 0.5 < near < 1.0 and far > 10                                     # 2.76 %: within sampling error
    study = {"controllers": [{"name": name, "score": score, "alpha": alpha, "collisions": 10, "episodes": 1000}
                             for name, score, alpha in check.COLUMNS.values()]}
    (tmp_path / "authors.json").write_text(json.dumps({"studies": {"3": study}}))
    run = check.run_table(tmp_path)
    assert list(run) == [("paper", 3)] and all(v == (10, 1000) for v in run[("paper", 3)].values())


def test_the_crowd_benchmark_runs(tmp_path):
    """``benchmarks/crowd.py --quick``: every controller's row, the calibrated event's coverage for SPARC's."""
    out = tmp_path / "crowd.json"
    proc = subprocess.run([sys.executable, str(RUN.parent / "crowd.py"), "--quick", "--out", str(out)],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    rows = json.loads(out.read_text())["rows"]
    assert {"reference", "sparc_path coupled, open loop", "sparc_path constant velocity, open loop"} <= set(rows)
    assert rows["reference"]["coverage"] is None
    assert all(0.0 < r["coverage"] <= 1.0 and r["nominal"] == 0.9 for name, r in rows.items() if name != "reference")
