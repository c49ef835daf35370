"""How long the crosswalk study's episodes.gif takes to draw (issue "Speed II": time outside the stages).

A small study (400 episodes, a briefly trained fit, no figures), then ``animate_episodes`` for the
report's two episodes of SPARC and the vanilla CBF side by side (102 frames), median of 3 after an
untimed first call. Run it on older code beside the current one (``git worktree add /tmp/old REV;
PYTHONPATH=/tmp/old/src python benchmarks/gif.py``) to compare::

    python benchmarks/gif.py [--out DIR]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np


def main(argv=None) -> int:
    from sparc.mlp import TrainConfig
    from sparc.pipeline import FitConfig
    from sparc.studies import paper, plotting

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=None, help="where the study and the GIF go (default: a temporary "
                                                              "directory)")
    args = parser.parse_args(argv)
    out = args.out or Path(tempfile.mkdtemp(prefix="sparc-gif-"))
    config = paper.PaperStudyConfig(episodes=400, figures=False, progress=False,
                                    fit=FitConfig(train_trajectories=100, val_trajectories=20, cal_trajectories=100,
                                                  train=TrainConfig(epochs=2)))
    study = paper.run(config, out=out)
    sims = {(s.controller["name"], s.controller["score"], s.controller["alpha"]): s for s in study.simulations}
    alpha = config.alphas[0]
    runs = {f"SPARC alpha={alpha:g}": sims[("sparc", "paper", alpha)], "Vanilla CBF": sims[("vanilla_cbf", None, None)]}
    reference = sims[("reference", None, None)]
    picks = list(np.flatnonzero(reference.summary.collided[:len(reference.trajectories)])[:2]) or [0]
    seconds = []
    for _ in range(4):
        start = time.perf_counter()
        path = plotting.animate_episodes(config.scenario, runs, picks, out / "episodes.gif")
        seconds.append(time.perf_counter() - start)
    print(f"episodes.gif ({len(picks)} episodes, {path.stat().st_size} bytes): {statistics.median(seconds[1:]):.2f} s "
          f"(median of 3 after the first, {seconds[0]:.2f} s)")
    return 0


if __name__ == "__main__":
    main()
