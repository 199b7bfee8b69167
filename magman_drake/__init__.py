"""magman-drake: trajectory planning and tracking for the MagMan platform, on Drake.

The names a Drake user composes with, importable from here (loaded on first use, so that
``import magman_drake`` stays light):

* the task and the system: :func:`load_scenario` / :class:`Scenario`, :func:`load_system_config`
  / :class:`SystemConfig`, :class:`Platform` / :class:`PlatformParams`;
* planning: :func:`plan` -> :class:`PlanResult` (``.trajectory``, a :class:`Trajectory`),
  :func:`verify_plan`, :class:`Replanner`;
* the diagram: :func:`make_station` -> :class:`Station`, :func:`make_controller` ->
  :class:`Controller` (ports ``coil_currents`` and ``ball_positions`` between them),
  :class:`Contacts`, :func:`configure_simulator`, and the whole loop in one call,
  :func:`assemble_closed_loop` / :func:`run_closed_loop`;
* :class:`MagmanError`, the base of every error that is the user's input.
"""

__version__ = "0.1.0"

_EXPORTS = {
    "MagmanError": "magman_drake.errors",
    "Platform": "magman_drake.model.platform",
    "PlatformParams": "magman_drake.model.platform",
    "Contacts": "magman_drake.model.contacts",
    "configure_simulator": "magman_drake.model.plant",
    "Scenario": "magman_drake.scenario",
    "load_scenario": "magman_drake.scenario",
    "SystemConfig": "magman_drake.config",
    "load_system_config": "magman_drake.config",
    "Trajectory": "magman_drake.trajectory",
    "plan": "magman_drake.planning.planner",
    "PlanResult": "magman_drake.planning.planner",
    "verify_plan": "magman_drake.planning.verify",
    "Replanner": "magman_drake.planning.replan",
    "Station": "magman_drake.station",
    "make_station": "magman_drake.station",
    "Controller": "magman_drake.controller",
    "make_controller": "magman_drake.controller",
    "ClosedLoop": "magman_drake.diagram",
    "assemble_closed_loop": "magman_drake.diagram",
    "run_closed_loop": "magman_drake.diagram",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'magman_drake' has no attribute {name!r}")
    import importlib

    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(list(globals()) + __all__)
