"""The concrete systems, agents, scenarios and environment of the SPARC paper and its authors' benchmark.

Built on the core interfaces (:class:`sparc.systems.ControlAffineSystem`,
:class:`sparc.agents.AgentModel`, :class:`sparc.scenarios.Scenario`); imported lazily.
"""

from importlib import import_module

_EXPORTS = {
    "RoadVehicle1D": "vehicles", "DoubleIntegrator2D": "vehicles",
    "PedestrianConfig": "pedestrians", "CoupledGaussianPedestrian": "pedestrians",
    "BrakeReactivePedestrian": "pedestrians",
    "SocialForceConfig": "social_force", "SocialForcePedestrian": "social_force",
    "ReleasedSocialForceConfig": "social_force", "ReleasedSocialForcePedestrian": "social_force",
    "CrosswalkScenario": "scenarios", "CrosswalkScenario2D": "scenarios", "CrowdScenario": "scenarios",
    "AuthorsScenario": "scenarios",
    "CrosswalkEnv": "envs",
}

__all__ = list(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(import_module(f".{_EXPORTS[name]}", __name__), name)
    raise AttributeError(f"module 'sparc.models' has no attribute {name!r}")
