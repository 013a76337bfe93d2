"""Lookup tables of one SUMO network around the central signalised junction ``TL``.

:func:`build_tables` reads the network once per scenario start through libsumo/TraCI and returns a
:class:`NetTables`: per-lane arrays (edge class, stop-line offset, speed limit, grade, neighbour lanes, the
control region), per-link signal tables (phase class of every link in every phase, time until the class
changes and until the next green) and the next lane along a route, so that everything per step is numpy
indexing. Naming follows IntersectionZoo: approaches ``X2TL`` (``X2TL_intern`` after a turn bay), exits
``TL2X``, ghost junctions ``X`` fed by ``XA2X``, ``XB2X``...
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Any

import numpy as np

_APPROACH_EDGE = re.compile(r"^([A-Z])2(?:TL)(_intern)?$")
_EXIT_EDGE = re.compile(r"^TL2([A-Z])$")


class LaneCodes(dict):
    """Lane id -> code; unknown lanes (should not happen) map to -1."""

    def __missing__(self, key: str) -> int:
        return -1


_DIRECTION_CLASS = {"r": 0, "R": 0, "s": 1, "l": 2, "L": 2, "t": 2}


def phase_class(state: str) -> int:
    """0 green (may pass), 1 yellow, 2 red (anything that must stop: r, s, u)."""
    if state in "gGoO":
        return 0
    if state in "yY":
        return 1
    return 2


@dataclass
class NetTables:
    """Per-lane and per-link lookup tables of one network (built once per scenario start)."""

    lane_code: dict[str, int]
    lane_offset: np.ndarray  # d = lane_offset - lanePosition  (signed distance to the stop line)
    lane_edge_class: np.ndarray  # 0 incoming, 1 junction, 2 outgoing
    lane_index: np.ndarray
    lane_speed: np.ndarray
    lane_grade: np.ndarray
    lane_left: np.ndarray  # code of the lane to the left on the same edge, -1 if none
    lane_right: np.ndarray
    lane_on_approach: np.ndarray  # bool: between the ghost junction and the stop line
    lane_controlled: np.ndarray  # bool: the control region (approach, inside TL, exit); feeders are not
    lane_link: dict[tuple[int, str], int]  # (lane code, exit approach) -> TL link index
    lane_link_arr: np.ndarray  # (n_lanes, 26): the same by exit code (A=0...), -1 if none
    next_lane: np.ndarray  # (n_lanes, 26): next lane along a route to that exit, -1 if none
    lane_length: np.ndarray
    approach_link: dict[tuple[str, str], int]  # (approach, exit) -> first TL link index
    direction: dict[tuple[str, str], int]  # (approach, exit) -> 0 right, 1 straight, 2 left
    phase_class: np.ndarray  # (n_phases, n_links)
    same_rest: np.ndarray  # (n_phases, n_links): time the class lasts after the phase ends
    green_rest: np.ndarray  # (n_phases, n_links): time to next green after the phase ends (0 if green)
    cycle: float


def build_tables(sumo: Any, tl_id: str, context: Any) -> NetTables:
    lanes = list(sumo.lane.getIDList())
    code = LaneCodes((lane, i) for i, lane in enumerate(lanes))
    n = len(lanes)
    edge_of = [sumo.lane.getEdgeID(lane) for lane in lanes]
    length = np.array([sumo.lane.getLength(lane) for lane in lanes])
    speed = np.array([sumo.lane.getMaxSpeed(lane) for lane in lanes])
    index = np.array([int(lane.rsplit("_", 1)[1]) for lane in lanes], dtype=np.int64)
    links = {lane: sumo.lane.getLinks(lane) for lane in lanes}

    tl_prefix = f":{tl_id}_"
    edge_class = np.zeros(n, dtype=np.int64)
    for i, (lane, edge) in enumerate(zip(lanes, edge_of)):
        if lane.startswith(tl_prefix):
            edge_class[i] = 1
        elif (
            _EXIT_EDGE.match(edge)
            or not (edge.startswith(":") or "2" in edge)
            or (_EXIT_EDGE.match(edge) is None and edge.startswith(f"{tl_id}2"))
        ):
            edge_class[i] = 2
    # lanes of the last approach edge: their links enter the TL junction
    final = np.array([any(lk[4].startswith(tl_prefix) for lk in links[lane]) for lane in lanes], dtype=bool)
    # distance from the lane end to the stop line, following links towards TL (incoming region only)
    down = np.full(n, np.inf)
    down[final] = 0.0
    for _ in range(8):  # a handful of edges at most between a feeder and TL
        changed = False
        for i, lane in enumerate(lanes):
            if final[i] or edge_class[i] != 0:
                continue
            best = down[i]
            for lk in links[lane]:
                succ, via = lk[0], lk[4]
                j = code.get(succ)
                if j is None or not math.isfinite(down[j]):
                    continue
                via_len = length[code[via]] if via in code else 0.0
                best = min(best, via_len + length[j] + down[j])
            if best < down[i]:
                down[i], changed = best, True
        if not changed:
            break
    # d = offset - lanePosition; past the stop line offset = -(distance already driven in the junction)
    offset = np.zeros(n)
    for i in range(n):
        if edge_class[i] == 0:
            offset[i] = length[i] + (down[i] if math.isfinite(down[i]) else 0.0)
    past = np.full(n, np.nan)
    fed_by_internal = {lk[0] for i in range(n) if edge_class[i] == 1 for lk in links[lanes[i]]}
    for i in range(n):
        if edge_class[i] == 1 and lanes[i] not in fed_by_internal:
            past[i] = 0.0  # first piece of a junction crossing
    for _ in range(4):  # internal lanes of TL come in at most a few pieces
        for i in range(n):
            if edge_class[i] != 1 or np.isnan(past[i]):
                continue
            for lk in links[lanes[i]]:
                j = code.get(lk[0])
                if j is not None and edge_class[j] in (1, 2):
                    cand = past[i] - length[i]
                    past[j] = cand if np.isnan(past[j]) else min(past[j], cand)
    offset[edge_class >= 1] = np.nan_to_num(past[edge_class >= 1], nan=0.0)
    approach_edge = np.array([bool(_APPROACH_EDGE.match(e)) for e in edge_of], dtype=bool)
    on_approach = approach_edge | np.array(
        [e.startswith(":") and not e.startswith(tl_prefix) and "_intern" in e for e in edge_of], dtype=bool
    )
    # IntersectionZoo's control region: the incoming approach, the junction TL and the exit; SUMO drives
    # the vehicles on the feeders (and through the ghost junctions before the approach)
    is_exit = np.array([bool(_EXIT_EDGE.match(e)) for e in edge_of], dtype=bool)
    in_region = on_approach | (edge_class == 1) | is_exit
    # left/right neighbour lanes on the same edge
    by_edge: dict[tuple[str, int], int] = {(edge_of[i], int(index[i])): i for i in range(n)}
    left = np.array([by_edge.get((edge_of[i], int(index[i]) + 1), -1) for i in range(n)], dtype=np.int64)
    right = np.array([by_edge.get((edge_of[i], int(index[i]) - 1), -1) for i in range(n)], dtype=np.int64)

    # grade: context grade on the approach (rise towards TL), minus the exit approach's grade on TL2X
    grade = np.zeros(n)
    names = {a.name: a for a in getattr(context, "approaches", ())}
    for i, e in enumerate(edge_of):
        m = _APPROACH_EDGE.match(e)
        if m and m.group(1) in names:
            grade[i] = names[m.group(1)].grade
        m = _EXIT_EDGE.match(e)
        if m and m.group(1) in names:
            grade[i] = -names[m.group(1)].grade

    # signal links
    controlled = sumo.trafficlight.getControlledLinks(tl_id)
    lane_link: dict[tuple[int, str], int] = {}
    approach_link: dict[tuple[str, str], int] = {}
    direction: dict[tuple[str, str], int] = {}
    dir_of_via: dict[str, str] = {}
    for lane in lanes:
        for lk in links[lane]:
            if lk[4]:
                dir_of_via[lk[4]] = lk[6]
    for li, conns in enumerate(controlled):
        for conn in conns:
            in_lane, out_lane, via = conn[0], conn[1], conn[2]
            m_in = _APPROACH_EDGE.match(sumo.lane.getEdgeID(in_lane))
            m_out = _EXIT_EDGE.match(sumo.lane.getEdgeID(out_lane))
            if not m_in or not m_out or in_lane not in code:
                continue
            key = (m_in.group(1), m_out.group(1))
            lane_link.setdefault((code[in_lane], key[1]), li)
            approach_link.setdefault(key, li)
            if key not in direction:
                direction[key] = _DIRECTION_CLASS.get(dir_of_via.get(via, "s"), 1)

    lane_link_arr = np.full((n, 26), -1, dtype=np.int64)
    for (lc, ex), li in lane_link.items():
        lane_link_arr[lc, exit_code(ex)] = li
    # next lane along a route (for the numpy leader search): internal lanes included
    next_lane = np.full((n, 26), -1, dtype=np.int64)
    for i, lane in enumerate(lanes):
        if edge_class[i] == 2:
            continue  # routes end on TL2X
        best, best_cost = -1, np.inf
        for lk in links[lane]:
            succ, via = lk[0], lk[4]
            j = code.get(succ)
            if j is None:
                continue
            step = code.get(via, j) if via else j
            if final[i]:  # into the junction: depends on the exit
                m_out = _EXIT_EDGE.match(edge_of[j])
                if m_out:
                    ec = exit_code(m_out.group(1))
                    if next_lane[i, ec] < 0:
                        next_lane[i, ec] = step
                continue
            cost = 0.0 if edge_class[i] == 1 else (down[j] if math.isfinite(down[j]) else np.inf)
            if best < 0 or cost < best_cost:
                best, best_cost = step, cost
        if not final[i] and best >= 0:
            next_lane[i, :] = best
    logic = current_logic(sumo, tl_id)
    states = [p.state for p in logic.phases]
    durations = np.array([float(p.duration) for p in logic.phases])
    n_links = max((len(s) for s in states), default=0)
    cls = np.array([[phase_class(s[k]) if k < len(s) else 0 for k in range(n_links)] for s in states], dtype=np.int64)
    n_phases = len(states)
    cycle = float(durations.sum())
    same_rest = np.zeros((n_phases, n_links))
    green_rest = np.zeros((n_phases, n_links))
    cap = 2.0 * cycle
    for p in range(n_phases):
        for k in range(n_links):
            total, q = 0.0, (p + 1) % n_phases
            for _ in range(n_phases - 1):
                if cls[q, k] != cls[p, k]:
                    break
                total += durations[q]
                q = (q + 1) % n_phases
            else:
                total = cap  # never changes
            same_rest[p, k] = min(total, cap)
            if cls[p, k] == 0:
                continue
            total, q, found = 0.0, (p + 1) % n_phases, False
            for _ in range(n_phases - 1):
                if cls[q, k] == 0:
                    found = True
                    break
                total += durations[q]
                q = (q + 1) % n_phases
            green_rest[p, k] = total if found else cap
    return NetTables(
        lane_code=code,
        lane_offset=offset,
        lane_edge_class=edge_class,
        lane_index=index,
        lane_speed=speed,
        lane_grade=grade,
        lane_left=left,
        lane_right=right,
        lane_on_approach=on_approach,
        lane_controlled=in_region,
        lane_link=lane_link,
        lane_link_arr=lane_link_arr,
        next_lane=next_lane,
        lane_length=length,
        approach_link=approach_link,
        direction=direction,
        phase_class=cls,
        same_rest=same_rest,
        green_rest=green_rest,
        cycle=cycle,
    )


def exit_code(name: str) -> int:
    """Exit approach letter -> 0..25 (0 for an unknown exit)."""
    return ord(name) - ord("A") if len(name) == 1 and "A" <= name <= "Z" else 0


def current_logic(sumo: Any, tl_id: str) -> Any:
    program = sumo.trafficlight.getProgram(tl_id)
    logics = sumo.trafficlight.getAllProgramLogics(tl_id)
    for logic in logics:
        if logic.programID == program:
            return logic
    return logics[0]
