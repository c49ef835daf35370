"""A vehicle that cannot stop instantly: double integrator, high-order CBF, multi-step regions.

The vehicle (``sparc.models.vehicles.DoubleIntegrator2D``) brakes at most 6 m/s^2 and swerves at most
2 m/s^2; its barrier has relative degree two, so the filter uses the high-order CBF
``psi_1 = h_dot + gamma h``, ``psi_1_dot + gamma2 psi_1 >= 0``. One-step regions come too late
for a vehicle that needs metres to brake: the horizon predictor forecasts 10 steps and the joint
horizon calibration gives a region for each, which the filter keeps out of. Prints Table I.

    python examples/vehicle2d.py           # 2e5 training samples, 1e4 episodes (minutes)
    python examples/vehicle2d.py --small   # seconds
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from sparc.studies.paper import PaperStudyConfig, run


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--small", action="store_true", help="tiny data, training and evaluation (seconds)")
    args = parser.parse_args(argv)
    config = PaperStudyConfig.vehicle2d(figures=False)
    if args.small:
        config = config.replace(**{"fit.train_trajectories": 60, "fit.val_trajectories": 10, "fit.cal_trajectories": 60,
                                   "fit.train.epochs": 2}, episodes=100, alphas=(0.15,), record=0)
    with tempfile.TemporaryDirectory() as out:
        run(config, out=out)
        print((Path(out) / "table.md").read_text())


if __name__ == "__main__":
    main()
