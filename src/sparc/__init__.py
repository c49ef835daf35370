"""SPARC: prediction-based safe control among coupled uncontrollable agents.

The core library, imported lazily (``import sparc`` loads neither PyTorch nor matplotlib). The
front door: :func:`fit` (collect, train, calibrate; :class:`FitConfig`) gives a
:class:`FittedSPARC`, whose controller a :class:`Runtime` runs a step at a time
(:meth:`Runtime.from_fit`), behind a :class:`SafetyFilter` or :class:`PathFilter`; closed-loop
calibration takes a :class:`ClosedLoopConfig`; :class:`SafetyFilterWrapper` puts a Gymnasium
env's policy behind SPARC. The paper's concrete systems, agents and scenarios are in
:mod:`sparc.models`, the studies that reproduce and extend it in :mod:`sparc.studies`::

    >>> import sparc
    >>> from sparc.models import CrosswalkScenario
    >>> CrosswalkScenario().steps
    100
"""

from importlib import import_module

__version__ = "0.1.0"

_EXPORTS = {
    "ControlAffineSystem": "systems", "FunctionalSystem": "systems",
    "AgentModel": "agents",
    "Scenario": "scenarios", "InitialState": "scenarios",
    "collect": "data", "TrajectoryDataset": "data",
    "Predictor": "prediction", "HorizonPredictor": "prediction", "PerAgentPredictor": "prediction",
    "MLPPredictor": "mlp", "TrainConfig": "mlp", "train_mlp": "mlp",
    "ConformalCalibrator": "conformal", "HorizonCalibrator": "conformal", "AgentCalibrator": "conformal",
    "BoxRegion": "regions",
    "SafetyFilter": "safety", "PathFilter": "safety",
    "Controller": "control", "ReferenceController": "control", "SPARCController": "control",
    "simulate": "simulation", "summarise": "metrics",
    "fit": "pipeline", "FitConfig": "pipeline", "FittedSPARC": "pipeline",
    "ClosedLoopConfig": "closed_loop", "Runtime": "runtime", "SafetyFilterWrapper": "wrappers",
    "SPARCError": "errors",
    "check_system": "checks", "check_agent": "checks", "check_predictor": "checks",
}

__all__ = ["__version__", *_EXPORTS]


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(import_module(f".{_EXPORTS[name]}", __name__), name)
    raise AttributeError(f"module 'sparc' has no attribute {name!r}")
