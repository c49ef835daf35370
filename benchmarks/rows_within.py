"""Are a run's rows inside the intervals of an earlier run's? (issue "Speed II": results up to reordering)

    python benchmarks/rows_within.py BEFORE AFTER

``BEFORE`` and ``AFTER`` are output directories of the same command on the same seeds, e.g. two
``sparc reproduce --full --out DIR`` runs (``DIR/results.json``) or two ``sparc benchmark authors
--full --out DIR`` runs (``DIR/authors_N/results.json``, one study per pedestrian count). For every
controller row (name, score, alpha) of every study, prints BEFORE's collision percentage with its
exact 95 % interval, AFTER's, and whether AFTER's lies inside BEFORE's interval; the same for the
row's coverage of its own event where both runs have it; then how many rows are identical (every
count equal) and how many are inside. Exit status 1 if a row of BEFORE is missing from AFTER or lies
outside.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def studies(directory: Path) -> dict[str, list[dict]]:
    """``{study: controllers}``: ``results.json`` itself, or one per ``*/results.json`` below."""
    own = directory / "results.json"
    paths = [own] if own.exists() else sorted(directory.glob("*/results.json"))
    if not paths:
        raise SystemExit(f"{directory} holds no results.json (nor */results.json)")
    return {"." if p == own else p.parent.name: json.loads(p.read_text())["controllers"] for p in paths}


def key(row: dict) -> tuple:
    return row["name"], row["score"], row["alpha"]


def compare(before: dict, after: dict) -> tuple[int, int, int]:
    """Print each row; return (rows, identical, inside)."""
    rows = identical = inside = 0
    print(f"{'study':10} {'controller':12} {'score':14} {'alpha':>5} {'before %':>24} {'after %':>8} in?"
          f" {'coverage before %':>26} {'after %':>8} in?")
    for study, controllers in before.items():
        found = {key(r): r for r in after.get(study, [])}
        for row in controllers:
            rows += 1
            new = found.get(key(row))
            name = f"{study:10} {row['name']:12} {str(row['score']):14} {str(row['alpha']):>5}"
            if new is None:
                print(f"{name} missing from AFTER")
                continue
            lo, hi = row["collision_ci95"]
            ok = lo <= new["collision_rate"] <= hi
            text = f"{name} {100 * row['collision_rate']:7.3f} [{100 * lo:6.3f}, {100 * hi:6.3f}] " \
                   f"{100 * new['collision_rate']:8.3f} {'yes' if ok else 'NO '}"
            if row.get("coverage_event_ci95") and new.get("coverage_event") is not None:
                clo, chi = row["coverage_event_ci95"]
                cover_ok = clo <= new["coverage_event"] <= chi
                ok &= cover_ok
                text += f" {100 * row['coverage_event']:7.3f} [{100 * clo:6.3f}, {100 * chi:6.3f}] " \
                        f"{100 * new['coverage_event']:8.3f} {'yes' if cover_ok else 'NO '}"
            print(text)
            same = all(new.get(k) == v for k, v in row.items() if k != "open_loop")
            identical += same
            inside += ok
    return rows, identical, inside


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("before", type=Path)
    parser.add_argument("after", type=Path)
    args = parser.parse_args(argv)
    rows, identical, inside = compare(studies(args.before), studies(args.after))
    print(f"{rows} rows: {identical} identical, {inside} inside BEFORE's intervals (collision and own-event "
          "coverage)")
    return 0 if inside == rows else 1


if __name__ == "__main__":
    raise SystemExit(main())
