"""Does a run of ``sparc benchmark authors`` reproduce the README's table?

    python benchmarks/authors_reproduced.py OUT [--readme README.md]

``OUT`` holds ``authors.json`` and/or ``authors_released.json`` (``--out`` of the benchmark). For
every collision percentage of the README's table "The authors' benchmark" (Random, SPARC path at
alpha 0.15 / 0.25 / 0.5, no conformal, one-step SPARC 0.15), prints the README's number, the run's,
and the two-proportion z statistic of their difference (the README's rounding to 0.01 % taken in
the run's favour), then per pedestrian model: how many cells are equal to the README's two
decimals, the largest |z|, and how many exceed 3. A rerun of the same code gives equal cells; a
change that moves results in their last bits (e.g. another rounding of a norm) gives cells within
sampling error: |z| around 1, rarely above 3.
"""

from __future__ import annotations

import argparse
import json
import math
import re
from pathlib import Path

#: README column -> (controller name, score, alpha) of the run's ``controllers``.
COLUMNS = {"Random": ("reference", None, None), "SPARC path 0.15": ("sparc_path", "horizon_agent", 0.15),
           "0.25": ("sparc_path", "horizon_agent", 0.25), "0.5": ("sparc_path", "horizon_agent", 0.5),
           "no conformal": ("path_point", None, None), "one-step SPARC 0.15": ("sparc", "paper", 0.15)}


def readme_table(text: str) -> dict:
    """``{(model, N): {column: percent}}`` from the README's authors' table (ours, the first number
    of each cell)."""
    lines = [line for line in text.splitlines() if line.startswith(("| paper |", "| released |"))]
    header = next(line for line in text.splitlines() if line.startswith("| model | N |"))
    names = [c.strip() for c in header.strip("|").split("|")]
    out = {}
    for line in lines:
        cells = [c.strip() for c in line.strip("|").split("|")]
        row = dict(zip(names, cells))
        values = {}
        for column in COLUMNS:
            key = next(n for n in names if n.startswith(column + " ") or n == column)
            values[column] = float(re.match(r"[0-9.]+", row[key]).group())
        out[(row["model"], int(row["N"]))] = values
    return out


def run_table(out: Path) -> dict:
    """``{(model, N): {column: (collisions, episodes)}}`` from a run's JSON documents."""
    table = {}
    for model, name in (("paper", "authors.json"), ("released", "authors_released.json")):
        path = out / name
        if not path.exists():
            continue
        doc = json.loads(path.read_text())
        for n, study in doc["studies"].items():
            by = {(c["name"], c["score"], c["alpha"]): c for c in study["controllers"]}
            table[(model, int(n))] = {column: (by[key]["collisions"], by[key]["episodes"])
                                      for column, key in COLUMNS.items() if key in by}
    return table


def z_statistic(readme_percent: float, collisions: int, episodes: int, readme_episodes: int) -> float:
    """Two-proportion z of the run's rate against the README's, whose rounding (+-0.005 %) is
    taken in the run's favour; 0 where they agree to the README's two decimals."""
    p = collisions / episodes
    if round(100 * p, 2) == readme_percent:
        return 0.0
    q = readme_percent / 100
    q = min(max(p, q - 5e-5), q + 5e-5)  # the README's value nearest the run's
    pooled = (collisions + q * readme_episodes) / (episodes + readme_episodes)
    spread = math.sqrt(max(pooled * (1 - pooled), 1e-12) * (1 / episodes + 1 / readme_episodes))
    return (p - q) / spread


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("out", type=Path, help="the benchmark's --out directory")
    parser.add_argument("--readme", type=Path, default=Path(__file__).resolve().parents[1] / "README.md")
    parser.add_argument("--readme-episodes", type=int, default=100_000, help="episodes per README row")
    args = parser.parse_args(argv)
    readme, run = readme_table(args.readme.read_text()), run_table(args.out)
    if not run:
        raise SystemExit(f"no authors.json or authors_released.json in {args.out}")
    summary = {}
    print("| model | N | column | README % | run % | z |\n| --- | --- | --- | --- | --- | --- |")
    for (model, n), cells in sorted(run.items()):
        if (model, n) not in readme:
            continue
        for column, (collisions, episodes) in cells.items():
            z = z_statistic(readme[(model, n)][column], collisions, episodes, args.readme_episodes)
            summary.setdefault(model, []).append(z)
            print(f"| {model} | {n} | {column} | {readme[(model, n)][column]:.2f} | "
                  f"{100 * collisions / episodes:.3f} | {z:+.2f} |")
    for model, zs in summary.items():
        print(f"{model}: {sum(z == 0 for z in zs)} of {len(zs)} cells equal to the README's two decimals, "
              f"largest |z| {max(abs(z) for z in zs):.2f}, {sum(abs(z) > 3 for z in zs)} above 3")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
