"""Several pedestrians: the crosswalk with N independent pedestrians, one region and barrier each.

Calibration takes the score over all pedestrians (max over pedestrians and steps), so the joint
guarantee covers all of them at once; the one-input CBF-QP with N constraints is solved exactly,
batched over episodes. Prints the table over N.

    python examples/several_pedestrians.py            # N = 1, 3, 9 at the default study scale (minutes)
    python examples/several_pedestrians.py --small    # seconds
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from sparc.studies.paper import PaperStudyConfig, run_pedestrians


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--small", action="store_true", help="tiny data, training and evaluation (seconds)")
    args = parser.parse_args(argv)
    config = PaperStudyConfig.default(alpha_sweep=(), figures=False)
    counts = (1, 3, 9)
    if args.small:
        config = config.replace(**{"fit.train_trajectories": 60, "fit.val_trajectories": 10, "fit.cal_trajectories": 60,
                                   "fit.train.epochs": 2}, episodes=400, alphas=(0.15,), record=0)
        counts = (1, 3)
    with tempfile.TemporaryDirectory() as out:
        run_pedestrians(config, counts, out=out)
        print((Path(out) / "pedestrians_table.md").read_text())


if __name__ == "__main__":
    main()
