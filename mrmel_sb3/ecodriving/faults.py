"""SUMO faults of the eco-driving simulations: what counts as one, the error raised, test injection.

A *fault* is a failure of one simulation that training survives (see
:class:`~mrmel_sb3.ecodriving.vec_env.EcoDrivingVecEnv`): libsumo/TraCI raising ``TraCIException`` or
``FatalTraCIError`` during a step, any error while a scenario is being built, loaded and warmed up (a
corrupt or missing network, netconvert failing, SUMO refusing the files), and the worker process dying
(killed, crashed inside SUMO) or not answering within ``step_timeout``. Other exceptions are not faults
and propagate, and so do :data:`PROGRAMMING_ERRORS` (``TypeError``...) even while a scenario starts.
"""

from __future__ import annotations

import contextlib
from typing import Any

#: Length limit of an error message in the fault log and in warnings.
MAX_MESSAGE = 300
#: Exceptions that are bugs wherever they are raised (never faults).
PROGRAMMING_ERRORS = (TypeError, AttributeError, NameError, AssertionError)


class ScenarioFailure(RuntimeError):
    """Every remaining scenario failed (or a pinned one did) too often: training cannot go on."""


def sumo_exceptions() -> tuple[type[BaseException], ...]:
    """The exception classes of libsumo and TraCI (those importable here)."""
    out: list[type[BaseException]] = []
    with contextlib.suppress(ImportError):
        import libsumo

        out += [libsumo.TraCIException, libsumo.FatalTraCIError]
    with contextlib.suppress(ImportError):
        from traci import exceptions

        out += [exceptions.TraCIException, exceptions.FatalTraCIError]
    return tuple(out)


def is_fault(sim: Any, error: BaseException) -> bool:
    """Whether an exception of a :class:`SlotSimulation` call is a fault (else it is a bug: propagate).

    :param sim: the simulation
    :param error: the exception
    """
    if not isinstance(error, Exception) or isinstance(error, PROGRAMMING_ERRORS):
        return False
    return bool(getattr(sim, "starting", False)) or isinstance(error, sumo_exceptions())


def one_line(error: BaseException | str, limit: int = MAX_MESSAGE) -> str:
    """``"Type: message"`` on one line, shortened to ``limit`` characters.

    :param error: an exception or a message
    :param limit: maximal length
    """
    text = error if isinstance(error, str) else f"{type(error).__name__}: {error}"
    text = " ".join(str(text).split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


def inject_fault(sim: Any, kind: str) -> None:
    """Make the next :meth:`SlotSimulation.step` fail inside libsumo, for real (tests, chaos drills).

    :param sim: the simulation (with a running episode)
    :param kind: ``"traci"``: remove a controlled AV from SUMO behind the simulation's back, so the next
        step's ``slowDown`` raises ``TraCIException`` (needs an occupied slot); ``"fatal"``: close SUMO, so
        the next ``simulationStep`` raises ``FatalTraCIError``
    """
    if kind == "traci":
        rows = [int(r) for r in sim._slot_row if r >= 0]
        if not rows:
            raise ValueError("inject_fault: kind='traci' needs an occupied slot; step until an AV got one")
        sim._sumo.vehicle.remove(sim._ids[rows[0]])
    elif kind == "fatal":
        sim._sumo.close()
    else:
        raise ValueError(f"inject_fault: kind={kind!r} is invalid; allowed 'traci', 'fatal'")
