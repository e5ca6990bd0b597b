"""The one table of lateral controllers: name, label, help, the ECU's ``STEERING_CMD.MODE`` and how to build it.

Scenario files, the command line (``hil sim``, ``hil resim``, ``hil sweep``),
:func:`hil.control.factory.make_controller`, plots and the ECU all read this
table; a controller is added by adding one :class:`ControllerInfo` here.
Every controller is a feedback PID (Eq. 9) with or without a delay
compensator around it (Fig. 9), so ``build`` receives the PID, the nominal
discrete model ``G_n`` and the Q filter (Eqs. 6-8) ready-made; a predictor
(``uses_delay``) also the options of :func:`hil.control.factory.make_controller`
(robust filter spec, longest delay, curvature delay).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from hil.errors import ConfigError

__all__ = ["ControllerInfo", "CONTROLLERS", "CONTROLLER_NAMES", "CONTROLLER_LABELS", "DELAY_CONTROLLERS",
           "controller_info", "check_controller_name", "controller_help"]


@dataclass(frozen=True)
class ControllerInfo:
    """One controller of the registry.

    Attributes
    ----------
    name
        The name used in scenario files, CSV columns and on the command line.
    label
        Human-readable label for plots and reports.
    help
        One line for ``--help`` texts.
    mode
        Name of its ``STEERING_CMD.MODE`` value (:class:`hil.can.enums.ControllerMode`).
    uses_delay
        Whether it is told the nominal round-trip delay (a predictor); only these take
        an online delay estimate (``estimate_delay``).
    needs_model, needs_q
        Whether ``build`` needs the nominal model ``G_n`` / the Q filter.
    build
        ``build(feedback, model, q_filter, known_delay_steps, **options)`` -> the controller;
        ``options`` (``spec``, ``max_delay_steps``, ``curvature_delay_steps``) for predictors only.
    """

    name: str
    label: str
    help: str
    mode: str
    build: Callable
    uses_delay: bool = False
    needs_model: bool = True
    needs_q: bool = False


def _pid(feedback, model, q_filter, known_delay_steps):
    return feedback


def _cdob(feedback, model, q_filter, known_delay_steps):
    from hil.control.cdob import StandardCdob

    return StandardCdob(feedback=feedback, model=model, q_filter=q_filter)


def _modified_cdob(feedback, model, q_filter, known_delay_steps):
    from hil.control.modified_cdob import ModifiedCdob

    return ModifiedCdob(feedback=feedback, model=model, q_filter=q_filter)


def _smith(feedback, model, q_filter, known_delay_steps, *, max_delay_steps=None, **_):
    from hil.control.smith import SmithPredictor

    return SmithPredictor(feedback=feedback, model=model, delay_steps=known_delay_steps,
                          max_delay_steps=max_delay_steps)


def _fsp(feedback, model, q_filter, known_delay_steps, *, spec, max_delay_steps=None, **_):
    from hil.control.fsp import FilteredSmithPredictor

    return FilteredSmithPredictor(feedback=feedback, model=model, delay_steps=known_delay_steps, spec=spec,
                                  max_delay_steps=max_delay_steps)


def _rcdob(feedback, model, q_filter, known_delay_steps, *, spec, max_delay_steps=None, curvature_delay_steps=0):
    from hil.control.rcdob import RobustModifiedCdob

    return RobustModifiedCdob(feedback=feedback, model=model, q_filter=q_filter, delay_steps=known_delay_steps,
                              curvature_delay_steps=curvature_delay_steps, spec=spec, max_delay_steps=max_delay_steps)


#: Every controller, in the order menus list them.
CONTROLLERS: dict[str, ControllerInfo] = {
    c.name: c
    for c in (
        ControllerInfo("cdob_pid", "modified CDOB + PID", "the paper's modified CDOB (Fig. 8) around the PID",
                       "MCDOB_PID", _modified_cdob, needs_q=True),
        ControllerInfo("pid", "PID only", "the parameter-space PID alone (Eq. 9)", "PID", _pid, needs_model=False),
        ControllerInfo("cdob", "standard CDOB + PID", "the standard CDOB (Fig. 6) around the PID", "CDOB_PID", _cdob,
                       needs_q=True),
        ControllerInfo("smith", "Smith predictor + PID (delay known)", "a Smith predictor told the nominal delay",
                       "SMITH_PID", _smith, uses_delay=True),
        ControllerInfo("fsp_pid", "filtered Smith predictor + PID",
                       "filtered Smith predictor for the integrating plant (docs/robustness.md)", "FSP_PID", _fsp,
                       uses_delay=True),
        ControllerInfo("rcdob_pid", "robust modified CDOB + PID",
                       "the modified CDOB with a low-frequency correction from the real plant (docs/robustness.md)",
                       "RCDOB_PID", _rcdob, uses_delay=True, needs_q=True),
    )
}

#: Controller names accepted in scenario files and on the command line.
CONTROLLER_NAMES: tuple[str, ...] = tuple(CONTROLLERS)

#: Human-readable labels for plots and reports.
CONTROLLER_LABELS: dict[str, str] = {n: c.label for n, c in CONTROLLERS.items()}

#: Controllers with a loop-delay parameter: the ones ``estimate_delay`` applies to.
DELAY_CONTROLLERS: tuple[str, ...] = tuple(n for n, c in CONTROLLERS.items() if c.uses_delay)


def controller_info(name: str) -> ControllerInfo:
    """The registry entry of ``name``; an unknown name is a one-line :class:`ConfigError`."""
    try:
        return CONTROLLERS[name]
    except (KeyError, TypeError):
        raise ConfigError(f"unknown controller {name!r}; choose one of {', '.join(CONTROLLER_NAMES)}") from None


def check_controller_name(name: str) -> str:
    """``name`` if it is a registered controller (else :class:`ConfigError`)."""
    return controller_info(name).name


def controller_help() -> str:
    """``name: help`` for every controller, for argparse help texts."""
    return "; ".join(f"{c.name}: {c.help}" for c in CONTROLLERS.values())
