"""Features of one eco-driving task at one penetration, for a task-level gate (:mod:`research.context_gate`).

A task is a signalised intersection with inflow on one approach (IntersectionZoo's ``approach`` tasks) or on
all of them. The features describe the inflow approach(es) and the signal: what decides whether gliding
to the green (GLOSA) keeps the queue short or builds a jam behind the gliding AVs. Each static feature also
appears multiplied by the penetration, so a linear gate can weigh it differently at 30 % and at 100 % AVs.

===================  =======================================================================
feature              meaning (the inflow approaches' mean where there are several)
===================  =======================================================================
penetration          AV penetration rate
lanes                lanes of the approach
log_length           natural log of the approach length (m)
speed_limit          speed limit (m/s)
grade                road grade (rise / run) x 10
demand               inflow (veh/h/lane) / 900
cycle                signal cycle (s) / 100
green_share          through green time / cycle (any green when there is no through movement)
red_time             cycle - through green (s) / 100
saturation           demand / (1800 veh/h/lane x green share), capped at 5: the approach's load
approaches           number of approaches with lanes
===================  =======================================================================
"""

from __future__ import annotations

import math

import numpy as np

from mrmel_sb3.ecodriving.context import ScenarioContext

__all__ = ["TASK_FEATURES", "task_features"]

#: saturation flow (veh/h/lane) of the load feature, and its cap
SATURATION_FLOW = 1800.0
SATURATION_CAP = 5.0

_STATIC: tuple[str, ...] = (
    "lanes",
    "log_length",
    "speed_limit",
    "grade",
    "demand",
    "cycle",
    "green_share",
    "red_time",
    "saturation",
    "approaches",
)
#: Names of the columns :func:`task_features` returns, in order.
TASK_FEATURES: tuple[str, ...] = ("penetration", *_STATIC, *(f"penetration*{n}" for n in _STATIC))


def _static(context: ScenarioContext) -> list[float]:
    rows = []
    cycle = context.signal.cycle
    for a in context.inflow_approaches:
        through = context.green_time(a.name, "s") or context.green_time(a.name)
        share = through / cycle if cycle > 0 else 1.0
        saturation = a.demand / (SATURATION_FLOW * max(share, 1e-3))
        rows.append(
            [
                float(a.lanes),
                math.log(a.length),
                a.speed_limit,
                10.0 * a.grade,
                a.demand / 900.0,
                cycle / 100.0,
                share,
                (cycle - through) / 100.0,
                min(saturation, SATURATION_CAP),
            ]
        )
    mean = np.mean(np.asarray(rows, dtype=np.float64), axis=0).tolist()
    return [*mean, float(len(context.approaches))]


def task_features(context: ScenarioContext, penetration: float | None = None) -> np.ndarray:
    """The :data:`TASK_FEATURES` of a task, shape ``(len(TASK_FEATURES),)``.

    :param context: the task's scenario context
    :param penetration: AV penetration (default: the context's own)
    """
    p = float(context.penetration if penetration is None else penetration)
    if not 0.0 <= p <= 1.0:
        raise ValueError(f"task_features: penetration={p!r} is invalid; must be in [0, 1]")
    static = _static(context)
    return np.asarray([p, *static, *(p * v for v in static)], dtype=np.float64)
