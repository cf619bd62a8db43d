"""Errors of the simulator; messages name the scenario, surface or parameter and the reason."""

from forcewatch.base.errors import ForcewatchError


class SimError(ForcewatchError):
    """Base error of sim_collect."""


class SceneError(SimError):
    """A scene or surface parameter is out of range or unknown."""


class ScenarioError(SimError):
    """A scenario or suite name or override is unknown or invalid."""


class SimulationError(SimError):
    """The simulation became unstable (NaN state, exploding contact or joint-limit hit)."""
