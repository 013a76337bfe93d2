"""One SUMO simulation of a signalised intersection whose AVs occupy a fixed number of slots.

:class:`SlotSimulation` owns one libsumo simulation (libsumo runs one simulation per process, so the
vectorised env hosts each one in its own worker process). It maps the AVs that are in the network to
``n_slots`` slots, applies one longitudinal acceleration per slot, and returns per-slot observations
(:mod:`~mrmel_sb3.ecodriving.observation`), rewards (:mod:`~mrmel_sb3.ecodriving.reward`), ``done``
flags and infos with the slot semantics of :class:`~mrmel_sb3.ecodriving.vec_env.EcoDrivingVecEnv`.

Episode (one "sim episode" = one scenario run):

- a scenario context is drawn (seeded RNG of the simulation), built into SUMO files
  (:func:`~mrmel_sb3.ecodriving.builder.build_scenario`, seed drawn per episode) and started with
  ``--step-length 0.5 --time-to-teleport -1 --collision.check-junctions --seed <episode seed>``;
- warm-up (default 25 s = 50 steps): SUMO drives everyone; vehicles that departed during the warm-up
  are excluded from the metrics;
- then every step: each AV in a slot gets ``setSpeed``-like control, a *near-instant slow-down*
  ``slowDown(v_target, 1 ms)`` with ``v_target = clip(v + a·dt, 0, lane speed limit)``: SUMO applies
  it for the next step only, and its safe speed (leader, signal) stays in force (speed mode 25: safe
  speed, right of way, red-light braking; no vType accel/decel caps). The
  lane-change guard of IntersectionZoo skips the action when SUMO is visibly slowing the car for a lane
  change (``|v_sumo − v_idm| ≥ 0.5`` and ``|v_sumo − v| ≥ 0.5``, with ``v_sumo`` SUMO's own speed
  without TraCI and ``v_idm`` the speed an IDM driver would have reached);
- AVs that depart take the lowest free slot; AVs beyond ``n_slots`` are driven by SUMO's own model
  (their vType's IDM) and counted in :attr:`EpisodeMetrics.n_av_uncontrolled`; they are still AVs for
  the penetration rate and in the metrics;
- the episode ends at the horizon (default 1000 s including the warm-up) or at a gridlock (more than
  150 vehicles in the network and a mean speed below 0.5 m/s): active slots are truncated, the metrics
  of the episode are handed out, a new scenario is drawn and started.

Action bounds: accelerations in ``[-3, 3]`` m/s² (:data:`ACTION_LOW`, :data:`ACTION_HIGH`), a
comfortable envelope containing the paper's ±0.1 constant experts and IDM/GLOSA outputs; SUMO's own
vType limits do not cut them (speed mode 25); SUMO's safe speed may.

State is read after each step with libsumo's per-vehicle getters (speed, lane, lane position and
SUMO's CO2 for every vehicle, plus SUMO's speed without TraCI for controlled AVs, for the guard):
subscriptions give the same values but SUMO evaluates them inside ``simulationStep`` and libsumo builds a
dict per vehicle, which cost about 1.5x as much; through TraCI (``gui=True``) they stay subscriptions,
one round trip per step. Neighbours are found in numpy from
all vehicles' lane positions: the leader along the vehicle's route (own lane, then up to two lanes
ahead through the junction, within 250 m), the follower on the own lane, and leader/follower on the
left and right lanes of the same edge. ``sumo_leader=True`` takes the leader from SUMO instead (a
subscription, slower). Observations, rewards and emissions are computed in numpy.
"""

from __future__ import annotations

import contextlib
import math
import operator
import os
import re
import time
import weakref
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from itertools import repeat
from typing import Any

import numpy as np

from mrmel_sb3.ecodriving.emissions import EmissionInputs, EmissionModel, SumoEmissionModel, make_emission_model
from mrmel_sb3.ecodriving.experts import MAX_ACCEL, MIN_ACCEL, IDMExpert, _clip
from mrmel_sb3.ecodriving.metrics import EpisodeMetrics, MetricsRecorder
from mrmel_sb3.ecodriving.observation import DESTINATIONS, FAR_GAP, NEIGHBOURS, ObservationLayout
from mrmel_sb3.ecodriving.reward import RewardConfig, individual_reward, share_rewards

#: Action bounds (m/s²).
ACTION_LOW = MIN_ACCEL
ACTION_HIGH = MAX_ACCEL
#: Gridlock: more than this many vehicles ...
GRIDLOCK_VEHICLES = 150
#: ... with a mean speed below this (m/s) ends the episode.
GRIDLOCK_SPEED = 0.5
#: Duration of the near-instant slow-down (s).
SLOWDOWN_DURATION = 1e-3
#: Lane-change guard threshold (m/s).
GUARD_THRESHOLD = 0.5
#: The SlotSimulation that holds this process's libsumo simulation (libsumo has one per process).
_LIBSUMO_OWNER: weakref.ref[SlotSimulation] | None = None
#: SUMO speed mode of controlled AVs: safe speed (1) + right of way (8) + brake hard at red (16).
AV_SPEED_MODE = 25

# libsumo / TraCI variable ids (traci.constants), fixed by the TraCI protocol
VAR_SPEED = 0x40
VAR_LANE_ID = 0x51
VAR_LANEPOSITION = 0x56
VAR_CO2EMISSION = 0x60
VAR_LEADER = 0x68
VAR_SPEED_WITHOUT_TRACI = 0xB1
TL_CURRENT_PHASE = 0x28
TL_NEXT_SWITCH = 0x2D

_ROW_ARRAYS = (
    "_r_is_av",
    "_r_electric",
    "_r_length",
    "_r_min_gap",
    "_r_age",
    "_r_vclass",
    "_r_fuel",
    "_r_emclass",
    "_r_prev_speed",
    "_r_exit",
    "_r_exit_code",
    "_r_default_link",
)
_APPROACH_EDGE = re.compile(r"^([A-Z])2(?:TL)(_intern)?$")
_EXIT_EDGE = re.compile(r"^TL2([A-Z])$")
_GET_SPEED = operator.itemgetter(VAR_SPEED)
_GET_LANE = operator.itemgetter(VAR_LANE_ID)
_GET_POS = operator.itemgetter(VAR_LANEPOSITION)
_GET_CO2 = operator.itemgetter(VAR_CO2EMISSION)
_GET_LEADER = operator.itemgetter(VAR_LEADER)
_GET_SPEED_WO = operator.itemgetter(VAR_SPEED_WITHOUT_TRACI)


class _LaneCodes(dict):
    """Lane id -> code; unknown lanes (should not happen) map to -1."""

    def __missing__(self, key: str) -> int:
        return -1


_DIRECTION_CLASS = {"r": 0, "R": 0, "s": 1, "l": 2, "L": 2, "t": 2}


def _sumo_module(gui: bool) -> Any:
    from mrmel_sb3.ecodriving.sumo_home import ensure_sumo_home

    ensure_sumo_home()
    if gui:
        import traci

        return traci
    import libsumo

    return libsumo


def _phase_class(state: str) -> int:
    """0 green (may pass), 1 yellow, 2 red (anything that must stop: r, s, u)."""
    if state in "gGoO":
        return 0
    if state in "yY":
        return 1
    return 2


@dataclass
class _NetTables:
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


def _build_tables(sumo: Any, tl_id: str, context: Any) -> _NetTables:
    lanes = list(sumo.lane.getIDList())
    code = _LaneCodes((lane, i) for i, lane in enumerate(lanes))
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
        lane_link_arr[lc, _exit_code(ex)] = li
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
                    ex = _exit_code(m_out.group(1))
                    if next_lane[i, ex] < 0:
                        next_lane[i, ex] = step
                continue
            cost = 0.0 if edge_class[i] == 1 else (down[j] if math.isfinite(down[j]) else np.inf)
            if best < 0 or cost < best_cost:
                best, best_cost = step, cost
        if not final[i] and best >= 0:
            next_lane[i, :] = best
    logic = _current_logic(sumo, tl_id)
    states = [p.state for p in logic.phases]
    durations = np.array([float(p.duration) for p in logic.phases])
    n_links = max((len(s) for s in states), default=0)
    cls = np.array([[_phase_class(s[k]) if k < len(s) else 0 for k in range(n_links)] for s in states], dtype=np.int64)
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
    return _NetTables(
        lane_code=code,
        lane_offset=offset,
        lane_edge_class=edge_class,
        lane_index=index,
        lane_speed=speed,
        lane_grade=grade,
        lane_left=left,
        lane_right=right,
        lane_on_approach=on_approach,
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


def _exit_code(name: str) -> int:
    """Exit approach letter -> 0..25 (0 for an unknown exit)."""
    return ord(name) - ord("A") if len(name) == 1 and "A" <= name <= "Z" else 0


def _current_logic(sumo: Any, tl_id: str) -> Any:
    program = sumo.trafficlight.getProgram(tl_id)
    logics = sumo.trafficlight.getAllProgramLogics(tl_id)
    for logic in logics:
        if logic.programID == program:
            return logic
    return logics[0]


def _resolve_vtype(vtypes: dict[str, Any], type_id: str) -> Any:
    info = vtypes.get(type_id)
    if info is None:  # e.g. "av_x@vehicle" copies SUMO makes of a vType
        info = vtypes.get(type_id.split("@", 1)[0])
    return info


class SlotSimulation:
    """One SUMO simulation with ``n_slots`` AV slots (see the module docstring for the semantics).

    :param scenarios: scenario contexts to draw from (a ``ScenarioSet`` or a sequence), or prebuilt
        ``BuiltScenario`` objects
    :param n_slots: number of AV slots
    :param horizon: sim episode length in simulated seconds, warm-up included
    :param warmup: uncontrolled warm-up (s)
    :param step_length: SUMO step (s)
    :param seed: seed of this simulation's RNG (scenario draws, episode seeds, fleet-reward draws)
    :param reward_config: reward weights
    :param emission_model: ``"sumo"``/``None``, an :class:`EmissionModel` or a function
    :param layout: observation layout
    :param gui: run ``sumo-gui`` through TraCI instead of libsumo
    :param cache_dir: cache directory of the builder
    :param lane_change_guard: apply IntersectionZoo's lane-change guard
    :param sim_index: index of this simulation in the vectorised env (for messages)
    :param penetration: override the penetration rate of every drawn context
    :param sumo_args: extra SUMO command-line arguments
    :param sumo_leader: take the own-lane leader from SUMO (``VAR_LEADER`` subscription, slower) instead of
        the numpy search along the route
    :param auto_restart: start the next sim episode as soon as one ends (``False``: stop, see :attr:`finished`)
    """

    #: read libsumo state with per-vehicle getters (``False``: subscriptions, as through TraCI; same values)
    _use_getters = True

    def __init__(
        self,
        scenarios: Any,
        n_slots: int = 32,
        horizon: float = 1000.0,
        warmup: float = 25.0,
        step_length: float = 0.5,
        seed: int = 0,
        reward_config: RewardConfig | None = None,
        emission_model: EmissionModel | Callable[[EmissionInputs], np.ndarray] | str | None = None,
        layout: ObservationLayout | None = None,
        gui: bool = False,
        cache_dir: str | os.PathLike | None = None,
        lane_change_guard: bool = True,
        sim_index: int = 0,
        penetration: float | None = None,
        sumo_args: Sequence[str] = (),
        auto_restart: bool = True,
        sumo_leader: bool = False,
    ) -> None:
        if not isinstance(n_slots, int | np.integer) or n_slots < 1:
            raise ValueError(f"SlotSimulation: n_slots={n_slots!r} is invalid; must be an integer >= 1")
        if not (isinstance(step_length, int | float) and 0 < step_length <= 5):
            raise ValueError(f"SlotSimulation: step_length={step_length!r} is invalid; must be in (0, 5] s")
        if not (isinstance(warmup, int | float) and warmup >= 0):
            raise ValueError(f"SlotSimulation: warmup={warmup!r} is invalid; must be >= 0 s")
        if not (isinstance(horizon, int | float) and horizon > warmup + step_length):
            raise ValueError(
                f"SlotSimulation: horizon={horizon!r} is invalid; must exceed warmup + one step ({warmup + step_length} s)"
            )
        if penetration is not None and not 0.0 <= penetration <= 1.0:
            raise ValueError(f"SlotSimulation: penetration={penetration!r} is invalid; must be in [0, 1]")
        self.scenarios = scenarios
        self._check_scenarios()
        self.n_slots = int(n_slots)
        self.horizon = float(horizon)
        self.warmup = float(warmup)
        self.step_length = float(step_length)
        self.seed = int(seed)
        self.reward_config = reward_config if reward_config is not None else RewardConfig()
        self.emission_model = make_emission_model(emission_model)
        self.layout = layout if layout is not None else ObservationLayout()
        self.gui = bool(gui)
        self.cache_dir = cache_dir
        self.lane_change_guard = bool(lane_change_guard)
        self.sim_index = int(sim_index)
        self.penetration = penetration
        self.sumo_args = tuple(sumo_args)
        self.auto_restart = bool(auto_restart)
        self.sumo_leader = bool(sumo_leader)
        self.finished = False
        self._idm = IDMExpert(self.layout)
        self._rng = np.random.default_rng([self.seed, self.sim_index])  # fleet-reward draws
        # scenario and episode-seed draws: their own stream, so the scenario sequence does not depend on how
        # many steps were taken (a resumed run continues it, see get_state)
        self._sampler_rng = np.random.default_rng([self.seed, self.sim_index, 1])
        self.excluded_scenarios: set[Any] = set()  # keys (see _draw_scenario) never drawn again
        self.scenario_key: Any = None
        self.scenario_name: str | None = None
        self._starting = False  # inside _start_episode: an exception there is a scenario load failure
        self._sumo: Any = None
        self._started = False
        self._episode = 0
        self._wall_start = time.time()
        self.last_metrics: EpisodeMetrics | None = None
        self._fixed_scenario: Any = None

    # -- scenarios --------------------------------------------------------------------------------
    def _check_scenarios(self) -> None:
        s = self.scenarios
        if hasattr(s, "sample"):
            return
        if not isinstance(s, Sequence) or len(s) == 0:
            raise ValueError(
                f"SlotSimulation: scenarios={s!r} is invalid; need a ScenarioSet or a non-empty sequence of contexts"
            )

    def _draw_scenario(self) -> Any:
        """Draw the next scenario (skipping :attr:`excluded_scenarios`); sets ``scenario_key``/``scenario_name``.

        The key of a scenario is its index in ``scenarios`` when they are a sequence, else its name.
        """
        item = self._fixed_scenario
        if item is not None:
            key = ("fixed", getattr(getattr(item, "context", item), "name", "?"))
        else:
            s, rng = self.scenarios, self._sampler_rng
            for _ in range(10_000):  # rejection of excluded scenarios (keeps a custom sampler's weights)
                if hasattr(s, "sample"):
                    item = s.sample(rng)
                    key = self._key_of(item)
                else:
                    key = int(rng.integers(len(s)))
                    item = s[key]
                if key not in self.excluded_scenarios:
                    break
            else:
                left = [i for i in range(len(s)) if i not in self.excluded_scenarios] if isinstance(s, Sequence) else []
                if not left:
                    raise ValueError(f"SlotSimulation: every scenario is excluded ({len(self.excluded_scenarios)})")
                key = left[int(rng.integers(len(left)))]
                item = s[key]
        self.scenario_key = key
        self.scenario_name = str(getattr(getattr(item, "context", item), "name", "?"))
        return item

    def _key_of(self, item: Any) -> Any:
        s = self.scenarios
        if isinstance(s, Sequence):
            source, index = self.__dict__.get("_index_by_id", (None, None))
            if source is not s:
                index = {id(c): i for i, c in enumerate(s)}
                self._index_by_id = (s, index)
            key = index.get(id(item))
            if key is not None:
                return key
        return str(getattr(getattr(item, "context", item), "name", "?"))

    def _build(self, item: Any, seed: int) -> Any:
        if hasattr(item, "net_file") and hasattr(item, "route_file"):
            if self.penetration is not None:
                raise ValueError("SlotSimulation: penetration override needs contexts, not prebuilt scenarios")
            return item
        from mrmel_sb3.ecodriving.builder import build_scenario

        context = item
        if self.penetration is not None:
            context = context.replace(penetration=float(self.penetration))
        return build_scenario(context, seed=seed, horizon=self.horizon, cache_dir=self.cache_dir)

    def set_scenario(self, item: Any) -> None:
        """Pin the scenario (a context or a built scenario) used by every following episode.

        :param item: scenario, or ``None`` to draw again from ``scenarios``
        """
        self._fixed_scenario = item

    # -- lifecycle --------------------------------------------------------------------------------
    def reset(self, seed: int | None = None, episode_seed: int | None = None) -> np.ndarray:
        """Start a new sim episode (drawing a scenario), run the warm-up and fill the slots.

        :param seed: reseed this simulation's RNG first
        :param episode_seed: demand and SUMO seed of this episode (default: drawn from the RNG)
        :return: slot observations, shape ``(n_slots, obs_dim)``
        """
        if seed is not None:
            self.seed = int(seed)
            self._rng = np.random.default_rng([self.seed, self.sim_index])
            self._sampler_rng = np.random.default_rng([self.seed, self.sim_index, 1])
        self._start_episode(episode_seed)
        return self._obs.copy()

    def _start_episode(self, episode_seed: int | None = None) -> None:
        self.finished = False
        self._starting = True
        item = self._draw_scenario()
        if episode_seed is None:
            episode_seed = int(self._sampler_rng.integers(0, 2**31 - 1))
        self.episode_seed = episode_seed
        self.built = self._build(item, episode_seed)
        self.context = self.built.context
        self.episode_seed = episode_seed
        self._launch(episode_seed)
        self._init_state()
        # warm-up: nobody is controlled
        n_warm = round(self.warmup / self.step_length)
        for _ in range(n_warm):
            self._advance(control=False)
        self._warm = False
        self._assign_free_slots()
        self._read_slots()
        self._starting = False

    def _sumo_cmd(self, seed: int) -> list[str]:
        binary = "sumo-gui" if self.gui else "sumo"
        if self.gui:
            from mrmel_sb3.ecodriving.sumo_home import sumo_binary

            binary = sumo_binary("sumo-gui")
        cmd = [
            binary,
            "-n",
            str(self.built.net_file),
            "-r",
            str(self.built.route_file),
            "--step-length",
            f"{self.step_length:g}",
            "--time-to-teleport",
            "-1",
            "--collision.check-junctions",
            "--seed",
            str(seed),
            "--no-step-log",
            "--no-warnings",
            "--duration-log.disable",
            "--end",
            f"{self.horizon + 10 * self.step_length:g}",
        ]
        add = getattr(self.built, "additional_files", ())
        if add:
            cmd += ["-a", ",".join(str(a) for a in add)]
        if self.gui:
            cmd += ["--start", "--quit-on-end"]
        return cmd + list(self.sumo_args)

    def _launch(self, seed: int) -> None:
        if self._sumo is None:
            self._sumo = _sumo_module(self.gui)
        cmd = self._sumo_cmd(seed)
        if self._started:
            self._sumo.load(cmd[1:])
        else:
            global _LIBSUMO_OWNER
            if not self.gui:
                owner = _LIBSUMO_OWNER() if _LIBSUMO_OWNER is not None else None
                if owner is not None and owner is not self and owner._started:
                    # libsumo is one global simulation per process: a second one would silently share it.
                    raise RuntimeError(
                        f"SlotSimulation: another simulation ({owner!r}) holds libsumo in this process; "
                        "close it first or run each simulation in its own process (EcoDrivingVecEnv does)"
                    )
                _LIBSUMO_OWNER = weakref.ref(self)
            self._sumo.start(cmd)
            self._started = True
        self._episode += 1

    def close(self) -> None:
        """Close the SUMO simulation."""
        if self._started and self._sumo is not None:
            with contextlib.suppress(Exception):  # already closed (e.g. the sumo-gui window by the user)
                self._sumo.close()
        self._started = False

    # -- per-episode state --------------------------------------------------------------------------
    def _init_state(self) -> None:
        sumo = self._sumo
        tl_id = getattr(self.built, "tl_id", "TL")
        self.tl_id = tl_id
        self.tables = _build_tables(sumo, tl_id, self.context)
        sumo.trafficlight.subscribe(tl_id, [TL_CURRENT_PHASE, TL_NEXT_SWITCH])
        self._vtypes = dict(self.built.vtypes)
        self._vtype_cache: dict[str, tuple] = {}
        self._route_cache: dict[str, tuple] = {}
        self._base_vars = [VAR_SPEED, VAR_LANE_ID, VAR_LANEPOSITION]
        if self.emission_model.uses_sumo_co2:
            self._base_vars.append(VAR_CO2EMISSION)
        self._av_vars = [*self._base_vars, VAR_LEADER] if self.sumo_leader else list(self._base_vars)
        if self.lane_change_guard:
            self._av_vars.append(VAR_SPEED_WITHOUT_TRACI)
        self._av_params = {VAR_LEADER: FAR_GAP}
        # libsumo: read state with per-vehicle getters of its C module instead of subscriptions (SUMO
        # evaluates subscriptions inside simulationStep and libsumo builds a dict per vehicle: measured
        # ~1.6x the cost of the getters); TraCI (sumo-gui) keeps the subscriptions (one round trip)
        self._native = getattr(sumo, "_libsumo", None) if self._use_getters else None
        self._alive_ids: list[str] = []  # vehicles in the network, sorted like SUMO's result maps
        self._alive_rows = np.zeros(0, dtype=np.int64)
        self._alive_dirty = False
        self._fresh = np.zeros(self.n_slots, dtype=bool)  # slot got its vehicle after the last _read_all
        # per-vehicle rows (monotonic within an episode)
        self._row_of: dict[str, int] = {}
        self._ids: list[str] = []
        self._route_of_row: dict[int, tuple] = {}
        for name in _ROW_ARRAYS:  # drop the previous episode's per-vehicle arrays
            self.__dict__.pop(name, None)
        self._cap = 0
        self._n_rows = 0
        self._grow(1024)
        # slots
        self._slot_row = np.full(self.n_slots, -1, dtype=np.int64)
        self._slot_of_row: dict[int, int] = {}
        self._slot_static = np.zeros((self.n_slots, self.layout.size), dtype=np.float32)
        self._slot_return = np.zeros(self.n_slots)
        self._slot_len = np.zeros(self.n_slots, dtype=np.int64)
        self._obs = self.layout.empty(self.n_slots)
        self._empty_obs = self.layout.empty(1)[0]
        self._pred_idm = np.full(self.n_slots, np.nan)
        self._sumo_speed = np.full(self.n_slots, np.nan)
        self._slot_speed = np.zeros(self.n_slots)
        self._slot_lane = np.full(self.n_slots, -1, dtype=np.int64)
        self._pending_avs: list[int] = []  # AV rows waiting for a free slot, in departure order
        self._warm = self.warmup > 0
        self._time = float(sumo.simulation.getTime())
        self._steps = 0
        ctx = self.context
        self.metrics_recorder = MetricsRecorder(
            scenario=getattr(ctx, "name", "?"),
            seed=self.episode_seed,
            horizon=self.horizon,
            warmup=self.warmup,
            step_length=self.step_length,
        )
        self._temperature = float(getattr(ctx, "temperature", 20.0))
        self._humidity = float(getattr(ctx, "humidity", 50.0))
        self._current: dict[str, Any] = {}

    def _grow(self, need: int) -> None:
        if need <= self._cap:
            return
        cap = max(need, 2 * self._cap)

        def grow(arr: np.ndarray | None, fill: Any, dtype: Any) -> np.ndarray:
            out = np.full(cap, fill, dtype=dtype)
            if arr is not None:
                out[: len(arr)] = arr
            return out

        g = getattr
        self._r_is_av = grow(g(self, "_r_is_av", None), False, bool)
        self._r_electric = grow(g(self, "_r_electric", None), False, bool)
        self._r_length = grow(g(self, "_r_length", None), 5.0, np.float64)
        self._r_min_gap = grow(g(self, "_r_min_gap", None), 2.5, np.float64)
        self._r_age = grow(g(self, "_r_age", None), 0.0, np.float64)
        self._r_vclass = grow(g(self, "_r_vclass", None), "", object)
        self._r_fuel = grow(g(self, "_r_fuel", None), "", object)
        self._r_emclass = grow(g(self, "_r_emclass", None), "", object)
        self._r_prev_speed = grow(g(self, "_r_prev_speed", None), np.nan, np.float64)
        self._r_exit = grow(g(self, "_r_exit", None), "", object)
        self._r_exit_code = grow(g(self, "_r_exit_code", None), 0, np.int64)
        self._r_default_link = grow(g(self, "_r_default_link", None), -1, np.int64)
        self._cap = cap

    # -- departures / slots ---------------------------------------------------------------------------
    def _on_departed(self, vid: str) -> None:
        sumo = self._sumo
        row = self._n_rows
        self._n_rows += 1
        self._grow(self._n_rows)
        self._row_of[vid] = row
        self._ids.append(vid)
        type_id = sumo.vehicle.getTypeID(vid)
        cached = self._vtype_cache.get(type_id)
        if cached is None:
            info = _resolve_vtype(self._vtypes, type_id)
            if info is None:  # a vType unknown to the builder: treat by its id prefix
                is_av = type_id.startswith("av")
                cached = (is_av, False, 5.0, 2.5, 0.0, "passenger", "gasoline", "")
            else:
                cached = (
                    bool(info.is_av),
                    bool(info.electric),
                    float(getattr(info, "length", 5.0)),
                    float(getattr(info, "min_gap", 2.5)),
                    float(info.age),
                    str(info.vehicle_class),
                    str(info.fuel),
                    str(info.emission_class),
                )
            self._vtype_cache[type_id] = cached
        (
            self._r_is_av[row],
            self._r_electric[row],
            self._r_length[row],
            self._r_min_gap[row],
            self._r_age[row],
            self._r_vclass[row],
            self._r_fuel[row],
            self._r_emclass[row],
        ) = cached
        route_id = sumo.vehicle.getRouteID(vid)
        route = self._route_cache.get(route_id)
        if route is None:
            approach, exit_ = "", ""
            for edge in sumo.vehicle.getRoute(vid):
                m = _APPROACH_EDGE.match(edge)
                if m:
                    approach = m.group(1)
                m = _EXIT_EDGE.match(edge)
                if m:
                    exit_ = m.group(1)
            route = (approach, exit_, self.tables.approach_link.get((approach, exit_), 0))
            self._route_cache[route_id] = route
        self._r_exit[row] = route[1]
        self._r_exit_code[row] = _exit_code(route[1])
        self._r_default_link[row] = route[2]
        self._r_prev_speed[row] = np.nan
        self.metrics_recorder.on_departed(row, self._time, warm=self._warm, is_av=bool(self._r_is_av[row]))
        if self._native is None:
            sumo.vehicle.subscribe(vid, self._base_vars)
        self._alive_dirty = True
        if self._r_is_av[row]:  # during the warm-up it waits for the end of the warm-up
            self._pending_avs.append(row)
        self._route_of_row[row] = route

    def _assign_free_slots(self) -> None:
        if not self._pending_avs:
            return
        free = np.flatnonzero(self._slot_row < 0)
        keep: list[int] = []
        k = 0
        for row in self._pending_avs:
            vid = self._ids[row]
            if vid not in self._row_of:  # left already
                continue
            if k < len(free):
                slot = int(free[k])
                k += 1
                self._slot_row[slot] = row
                self._slot_of_row[row] = slot
                self._slot_static[slot] = self._static_features(row)
                self._slot_return[slot] = 0.0
                self._slot_len[slot] = 0
                self._pred_idm[slot] = np.nan
                if self._native is None:
                    self._sumo.vehicle.subscribe(vid, self._av_vars, parameters=self._av_params)
                self._fresh[slot] = True
                # Keep SUMO's safe speed, right of way and red-light braking, but not the vType's accel /
                # decel caps: the policy's [-3, 3] m/s² must be realisable, and a capped brake (1.67 m/s²
                # for the nominal car) behind a stopped queue made controlled AVs rear-end (measured: 52
                # collisions in 300 s of GLOSA at 100 %, 4 with this mode, as many as all-human traffic).
                self._sumo.vehicle.setSpeedMode(vid, AV_SPEED_MODE)
                self.metrics_recorder.n_av_controlled += 1
            else:
                keep.append(row)
        # AVs that found no slot now stay with SUMO's driver for good (counted once)
        self.metrics_recorder.n_av_uncontrolled += len(keep)
        self._pending_avs = []

    def _static_features(self, row: int) -> np.ndarray:
        # the same for every vehicle of one route and vehicle kind in an episode: cached per episode
        key = (
            self._route_of_row[row],
            self._r_electric[row],
            self._r_vclass[row],
            self._r_fuel[row],
            self._r_age[row],
        )
        cache = self.__dict__.get("_static_cache")
        if cache is None or cache[0] is not self.tables:
            cache = self._static_cache = (self.tables, {})
        out = cache[1].get(key)
        if out is None:
            out = cache[1][key] = self._compute_static_features(row)
        return out

    def _compute_static_features(self, row: int) -> np.ndarray:
        lay = self.layout
        out = np.zeros(lay.size, dtype=np.float32)
        ctx = self.context
        approach_name, exit_name, _ = self._route_of_row[row]
        d = self.tables.direction.get((approach_name, exit_name), 1)
        out[lay.index("destination") + d] = 1.0

        def put(name: str, value: float) -> None:
            out[lay.index(name)] = value / lay.scale(name)

        put("penetration", float(ctx.penetration))
        try:
            appr = ctx.approach(approach_name)
            put("green_time", ctx.green_time(approach_name))
            put("red_time", ctx.red_time(approach_name))
            put("speed_limit", appr.speed_limit)
            put("lane_length", appr.length)
            put("grade", appr.grade)
        except (ValueError, AttributeError):
            pass
        put("cycle", self.tables.cycle)
        put("temperature", self._temperature)
        put("humidity", self._humidity)
        put("electric", float(self._r_electric[row]))
        if self._r_vclass[row] in lay.vehicle_classes:
            out[lay.index("vehicle_class") + lay.vehicle_classes.index(self._r_vclass[row])] = 1.0
        if self._r_fuel[row] in lay.fuels:
            out[lay.index("fuel") + lay.fuels.index(self._r_fuel[row])] = 1.0
        put("age", float(self._r_age[row]))
        put("active", 1.0)
        return out

    # -- stepping -------------------------------------------------------------------------------------
    def _advance(self, control: bool) -> None:
        """One SUMO step plus bookkeeping of departures, arrivals, state and metrics."""
        sumo = self._sumo
        sumo.simulationStep()
        self._time = float(sumo.simulation.getTime())
        self._steps += 1
        rec = self.metrics_recorder
        rec.collisions += sumo.simulation.getCollidingVehiclesNumber()
        rec.teleports += sumo.simulation.getStartingTeleportNumber()
        self._arrived_rows = []
        for vid in sumo.simulation.getArrivedIDList():
            row = self._row_of.pop(vid, None)
            if row is not None:
                self._arrived_rows.append(row)
                rec.on_arrived(row, self._time)
                self._alive_dirty = True
        for vid in sumo.simulation.getDepartedIDList():
            self._on_departed(vid)
        if self._warm and self._time >= self.warmup - 1e-9:
            rec.warmup_end = self._time
        self._read_all()

    def _read_all(self) -> None:
        sumo = self._sumo
        native = self._native
        self._fresh[:] = False
        sumo_co2 = None
        if native is not None:
            # the vehicles that departed and did not arrive, in SUMO's (sorted) order, rebuilt on changes only
            if self._alive_dirty:
                self._alive_ids = sorted(self._row_of)
                self._alive_rows = np.fromiter(
                    map(self._row_of.__getitem__, self._alive_ids), dtype=np.int64, count=len(self._alive_ids)
                )
                self._alive_dirty = False
            ids = self._alive_ids
            n = len(ids)
            res = vals = None
            rows = self._alive_rows
            speed = np.fromiter(map(native.vehicle_getSpeed, ids), dtype=np.float64, count=n)
            lanes = np.fromiter(
                map(self.tables.lane_code.__getitem__, map(native.vehicle_getLaneID, ids)), dtype=np.int64, count=n
            )
            pos = np.fromiter(map(native.vehicle_getLanePosition, ids), dtype=np.float64, count=n)
            if self.emission_model.uses_sumo_co2:
                sumo_co2 = np.fromiter(map(native.vehicle_getCO2Emission, ids), dtype=np.float64, count=n)
        else:
            res = sumo.vehicle.getAllSubscriptionResults()
            n = len(res)
            vals = list(res.values())
            rows = np.fromiter(map(self._row_of.__getitem__, res), dtype=np.int64, count=n)
            speed = np.fromiter(map(_GET_SPEED, vals), dtype=np.float64, count=n)
            lanes = np.fromiter(map(self.tables.lane_code.__getitem__, map(_GET_LANE, vals)), dtype=np.int64, count=n)
            pos = np.fromiter(map(_GET_POS, vals), dtype=np.float64, count=n)
            if self.emission_model.uses_sumo_co2:
                sumo_co2 = np.fromiter(map(_GET_CO2, vals), dtype=np.float64, count=n)
        prev = self._r_prev_speed[rows]
        accel = (speed - prev) / self.step_length
        accel[np.isnan(prev)] = 0.0  # first step of a vehicle
        self._r_prev_speed[rows] = speed
        safe_lanes = np.maximum(lanes, 0)
        model = self.emission_model
        if type(model) is SumoEmissionModel:  # fast path of the default model (same result)
            emission = sumo_co2 * (self.step_length / 1000.0)
            emission[self._r_electric[rows]] = 0.0
        elif n:
            inputs = EmissionInputs(
                speed=speed,
                acceleration=accel,
                grade=self.tables.lane_grade[safe_lanes],
                temperature=np.full(n, self._temperature),
                humidity=np.full(n, self._humidity),
                electric=self._r_electric[rows],
                vehicle_class=self._r_vclass[rows],
                fuel=self._r_fuel[rows],
                age=self._r_age[rows],
                emission_class=self._r_emclass[rows],
                step_length=self.step_length,
                sumo_co2=sumo_co2,
            )
            emission = np.asarray(model(inputs), dtype=np.float64)
        else:
            emission = np.zeros(0)
        on_approach = self.tables.lane_on_approach[safe_lanes] & (lanes >= 0)
        self.metrics_recorder.on_step(rows, speed, emission, on_approach, warm=self._warm)
        idx_of_row = np.full(self._n_rows, -1, dtype=np.int64)
        idx_of_row[rows] = np.arange(n)
        self._current = {
            "idx_of_row": idx_of_row,
            "res": res,
            "vals": vals,
            "rows": rows,
            "speed": speed,
            "lanes": lanes,
            "pos": pos,
            "accel": accel,
            "emission": emission,
        }

    def _read_slots(self) -> None:
        """Observations of the occupied slots from the current state (numpy)."""
        cur = self._current
        lay = self.layout
        t = self.tables
        obs = self._obs
        obs[:] = 0.0
        occ = np.flatnonzero(self._slot_row >= 0)
        self._occ = occ
        if len(occ) == 0 or not cur:
            return
        idx_of_row = cur["idx_of_row"]
        slot_rows = self._slot_row[occ]
        idx = idx_of_row[slot_rows]
        present = idx >= 0  # a slot vehicle is always present (arrivals were removed), but stay safe
        occ, idx, slot_rows = occ[present], idx[present], slot_rows[present]
        self._occ = occ
        speed = cur["speed"][idx]
        lanes = cur["lanes"][idx]
        safe = np.maximum(lanes, 0)
        pos = cur["pos"][idx]
        d = t.lane_offset[safe] - pos
        d = _clip(d, -2 * lay.distance_scale, 2 * lay.distance_scale)
        # signal
        tl = self._sumo.trafficlight.getSubscriptionResults(self.tl_id)
        phase = int(tl[TL_CURRENT_PHASE])
        remaining = max(float(tl[TL_NEXT_SWITCH]) - self._time, 0.0)
        lane_link = t.lane_link_arr[safe, self._r_exit_code[slot_rows]]
        link = np.where((lanes >= 0) & (lane_link >= 0), lane_link, self._r_default_link[slot_rows])
        n_links = t.phase_class.shape[1]
        link = _clip(link, 0, max(n_links - 1, 0))
        cls = t.phase_class[phase, link] if n_links else np.zeros(len(occ), dtype=np.int64)
        t_switch = remaining + (t.same_rest[phase, link] if n_links else 0.0)
        t_green = np.where(cls == 0, 0.0, remaining + (t.green_rest[phase, link] if n_links else 0.0))
        # neighbours from all vehicles' lane positions (numpy); optionally SUMO's own leader
        native = self._native
        if native is None:
            vals = cur["vals"]
            slot_vals = [vals[i] for i in idx.tolist()]
        else:
            ids = self._ids
            slot_ids = [ids[r] for r in slot_rows.tolist()]
        self._slot_exit_codes = self._r_exit_code[slot_rows]
        neigh = self._neighbours(idx, lanes, pos)
        if self.sumo_leader:
            if native is None:
                leader = self._subscribed_leaders(slot_vals, slot_rows)
            else:
                get_leader = self._sumo.vehicle.getLeader
                leader = [get_leader(vid, FAR_GAP) or ("", -1.0) for vid in slot_ids]
            neigh["leader"] = self._sumo_leaders(leader, slot_rows, idx_of_row, cur["speed"])
        cols, scales, phase_col, edge_col = self._obs_columns()
        m = len(occ)
        # the dynamic fields in one (m, k) block divided by their scales (element-wise as field by field)
        block = np.empty((m, len(cols)))
        block[:, 0] = speed
        block[:, 1] = d
        block[:, 2] = t_switch
        block[:, 3] = t_green
        block[:, 4] = t.lane_index[safe]
        for k, name in enumerate(NEIGHBOURS):
            gap, sp = neigh[name]
            block[:, 5 + 2 * k] = sp
            block[:, 6 + 2 * k] = gap
        base = self._slot_static[occ]
        base[:, cols] = block / scales
        rng = np.arange(m)
        base[rng, phase_col + cls] = 1.0
        base[rng, edge_col + np.where(lanes >= 0, t.lane_edge_class[safe], 2)] = 1.0
        obs[occ] = base
        self._slot_speed[occ] = speed
        self._slot_lane[occ] = lanes
        if self.lane_change_guard:
            if native is not None:
                wo = np.fromiter(map(native.vehicle_getSpeedWithoutTraCI, slot_ids), dtype=np.float64, count=m)
                # a slot assigned after the last state read has no value yet (as with a subscription)
                wo[self._fresh[occ]] = math.nan
                self._sumo_speed[occ] = wo
            else:
                try:
                    self._sumo_speed[occ] = list(map(_GET_SPEED_WO, slot_vals))
                except KeyError:
                    self._sumo_speed[occ] = [v.get(VAR_SPEED_WITHOUT_TRACI, math.nan) for v in slot_vals]

    def _obs_columns(self) -> tuple[np.ndarray, np.ndarray, int, int]:
        """Columns and scales of the per-step fields (speed, distance, signal times, lane index, neighbours)."""
        cached = self.__dict__.get("_obs_cols")
        if cached is None or cached[0] is not self.layout:
            lay = self.layout
            names = ["speed", "stop_line_distance", "time_to_switch", "time_to_green", "lane_index"]
            for n in NEIGHBOURS:
                names += [f"{n}_speed", f"{n}_gap"]
            cols = np.array([lay.index(n) for n in names], dtype=np.int64)
            scales = np.array([lay.scale(n) for n in names], dtype=np.float64)
            cached = (lay, (cols, scales, lay.index("phase"), lay.index("edge")))
            self._obs_cols = cached
        return cached[1]

    def _neighbours(self, idx: np.ndarray, lanes: np.ndarray, pos: np.ndarray) -> dict[str, tuple]:
        """Follower and side-lane leader/follower of the slot vehicles, from all vehicles' lane positions.

        The own, left and right target lanes are searched in one batch (3 x the slots): the same
        element-wise arithmetic as one search per lane, fewer numpy calls.
        """
        cur = self._current
        all_lanes = cur["lanes"]
        all_pos = cur["pos"]
        all_speed = cur["speed"]
        all_rows = cur["rows"]
        length = self._r_length[all_rows]
        order = np.lexsort((all_pos, all_lanes))
        s_lanes = all_lanes[order]
        s_pos = all_pos[order]
        key_scale = 1e5  # lane positions are < 100 km
        s_key = s_lanes * key_scale + s_pos
        ego_len = self._r_length[all_rows[idx]]
        t = self.tables
        m = len(idx)
        n_sorted = len(s_key)
        safe = np.maximum(lanes, 0)
        valid = lanes >= 0
        # target lanes: own, left, right (-1: none)
        tl = np.concatenate([lanes, np.where(valid, t.lane_left[safe], -1), np.where(valid, t.lane_right[safe], -1)])
        pos3 = np.concatenate([pos, pos, pos])
        q = tl * key_scale + pos3
        hi = s_key.searchsorted(q, side="right")
        lo = s_key.searchsorted(q, side="left") - 1  # the vehicle just behind (on the own lane: behind the ego)
        valid3 = tl >= 0
        # followers of the three target lanes
        lo_c = np.maximum(lo, 0)
        fol_ok = valid3 & (lo >= 0) & (s_lanes[lo_c] == tl)
        fi = order[lo_c]
        fol_gap = _clip(
            np.where(fol_ok, pos3 - np.concatenate([ego_len, ego_len, ego_len]) - all_pos[fi], FAR_GAP), 0.0, FAR_GAP
        )
        fol_sp = np.where(fol_ok, all_speed[fi], 0.0)
        # leaders of the side lanes: the first vehicle strictly ahead
        hs, ts, ps = hi[m:], tl[m:], pos3[m:]
        hi_c = np.minimum(hs, n_sorted - 1)
        lead_ok = valid3[m:] & (hs < n_sorted) & (s_lanes[hi_c] == ts)
        li = order[hi_c]
        lead_gap = _clip(np.where(lead_ok, all_pos[li] - length[li] - ps, FAR_GAP), 0.0, FAR_GAP)
        lead_sp = np.where(lead_ok, all_speed[li], 0.0)
        return {
            "leader": self._leader(lanes, pos, hi[:m], order, s_lanes, s_key, all_pos, all_speed, length, key_scale),
            "follower": (fol_gap[:m], fol_sp[:m]),
            "left_leader": (lead_gap[:m], lead_sp[:m]),
            "left_follower": (fol_gap[m : 2 * m], fol_sp[m : 2 * m]),
            "right_leader": (lead_gap[m:], lead_sp[m:]),
            "right_follower": (fol_gap[2 * m :], fol_sp[2 * m :]),
        }

    def _leader(
        self,
        lanes: np.ndarray,
        pos: np.ndarray,
        hi: np.ndarray,
        order: np.ndarray,
        s_lanes: np.ndarray,
        s_key: np.ndarray,
        all_pos: np.ndarray,
        all_speed: np.ndarray,
        length: np.ndarray,
        key_scale: float,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Leader along the route: ahead on the own lane, else the last vehicle of the next two lanes."""
        t = self.tables
        n_sorted = len(s_key)
        m = len(lanes)
        if n_sorted == 0 or m == 0:
            return np.full(m, FAR_GAP), np.zeros(m)
        valid = lanes >= 0
        hi_c = np.minimum(hi, n_sorted - 1)
        same = valid & (hi < n_sorted) & (s_lanes[hi_c] == lanes)
        li = order[hi_c]
        gap = np.where(same, all_pos[li] - length[li] - pos, np.inf)
        speed = np.where(same, all_speed[li], 0.0)
        exit_code = self._slot_exit_codes
        ahead = np.where(valid, t.lane_length[np.maximum(lanes, 0)] - pos, 0.0)  # to the end of the own lane
        lane = lanes
        todo = valid & ~same
        for _ in range(2):  # a junction crossing is one or two internal lanes
            lane = np.where(todo & (lane >= 0), t.next_lane[np.maximum(lane, 0), exit_code], -1)
            todo &= lane >= 0
            if not todo.any():
                break
            first = np.searchsorted(s_key, lane * key_scale - 1.0, side="left")
            f_c = np.minimum(first, n_sorted - 1)
            found = todo & (first < n_sorted) & (s_lanes[f_c] == lane)
            fi = order[f_c]
            gap = np.where(found, ahead + all_pos[fi] - length[fi], gap)
            speed = np.where(found, all_speed[fi], speed)
            ahead = ahead + np.where(todo, t.lane_length[np.maximum(lane, 0)], 0.0)
            todo &= ~found & (ahead < FAR_GAP)
        missing = ~np.isfinite(gap) | (gap >= FAR_GAP)
        return np.where(missing, FAR_GAP, np.maximum(gap, 0.0)), np.where(missing, 0.0, speed)

    def _subscribed_leaders(self, slot_vals: list, slot_rows: np.ndarray) -> list:
        """SUMO's leader of the slot vehicles from their ``VAR_LEADER`` subscription (TraCI)."""
        try:
            return list(map(_GET_LEADER, slot_vals))
        except KeyError:  # a vehicle that got its slot this step has no leader result yet: ask once
            get_leader = self._sumo.vehicle.getLeader
            ids = self._ids
            return [
                v.get(VAR_LEADER) or get_leader(ids[r], FAR_GAP) or ("", -1.0)
                for v, r in zip(slot_vals, slot_rows.tolist())
            ]

    def _sumo_leaders(
        self, leader: list, slot_rows: np.ndarray, idx_of_row: np.ndarray, speeds: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """SUMO's leader ``(id, distance)`` of the slot vehicles -> bumper gap and speed."""
        if not leader:
            return np.zeros(0), np.zeros(0)
        lead_ids, lead_dist = zip(*leader)
        lead_row = np.fromiter(map(self._row_of.get, lead_ids, repeat(-1)), dtype=np.int64, count=len(leader))
        lead_idx = np.where(lead_row >= 0, idx_of_row[np.maximum(lead_row, 0)], -1)
        has = lead_idx >= 0
        gap = np.minimum(np.where(has, np.asarray(lead_dist) + self._r_min_gap[slot_rows], FAR_GAP), FAR_GAP)
        return gap, np.where(has, speeds[np.maximum(lead_idx, 0)], 0.0)

    def _apply_actions(self, actions: np.ndarray) -> None:
        occ = self._occ
        if len(occ) == 0:
            return
        a = _clip(actions[occ, 0].astype(np.float64), ACTION_LOW, ACTION_HIGH)
        v = self._slot_speed[occ]
        lanes = self._slot_lane[occ]
        limit = np.where(lanes >= 0, self.tables.lane_speed[np.maximum(lanes, 0)], np.inf)
        target = _clip(v + a * self.step_length, 0.0, limit)
        apply = np.ones(len(occ), dtype=bool)
        if self.lane_change_guard:
            sumo_v = self._sumo_speed[occ]
            pred = self._pred_idm[occ]
            known = ~np.isnan(pred) & ~np.isnan(sumo_v)
            skip = known & (np.abs(sumo_v - pred) >= GUARD_THRESHOLD) & (np.abs(sumo_v - v) >= GUARD_THRESHOLD)
            apply &= ~skip
            self.metrics_recorder.guard_skips += int(skip.sum())
            # what an IDM driver would reach by the next step
            self._pred_idm[occ] = v + self._idm.acceleration(self._obs[occ]) * self.step_length
        native = getattr(self._sumo, "_libsumo", None)  # skip libsumo's Python wrapper
        slow_down = getattr(native, "vehicle_slowDown", None) or self._sumo.vehicle.slowDown
        rows = self._slot_row[occ][apply]
        vids = map(self._ids.__getitem__, rows.tolist())
        for _ in map(slow_down, vids, target[apply].tolist(), repeat(SLOWDOWN_DURATION)):
            pass

    def check_actions(self, actions: np.ndarray, offset: int = 0, who: str = "SlotSimulation") -> np.ndarray:
        """Validate a ``(n_slots, 1)`` action batch; raise on NaN/inf naming the first bad slot.

        :param actions: actions
        :param offset: index of slot 0 in the caller's numbering
        :param who: name used in the message
        :return: the actions as float64, shape ``(n_slots, 1)``
        """
        arr = np.asarray(actions, dtype=np.float64)
        if arr.ndim == 1:
            arr = arr[:, None]
        if arr.shape != (self.n_slots, 1):
            raise ValueError(f"{who}: actions of shape {np.shape(actions)} are invalid; expected ({self.n_slots}, 1)")
        bad = np.flatnonzero(~np.isfinite(arr[:, 0]))
        if len(bad):
            k = int(bad[0])
            raise ValueError(
                f"{who}: action for env {offset + k} (sim {self.sim_index}, slot {k}) is {arr[k, 0]}; actions must be finite"
            )
        return arr

    def step(self, actions: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[dict[str, Any]]]:
        """Apply one acceleration per slot and advance one step.

        :param actions: accelerations (m/s²), shape ``(n_slots, 1)``; empty slots are ignored;
            ``None`` leaves every AV to SUMO's own driver for this step
        :return: observations ``(n_slots, obs_dim)``, rewards, dones, infos (one dict per slot)
        """
        if self.finished:
            raise ValueError("SlotSimulation.step: the sim episode has ended and auto_restart=False; call reset()")
        prev_obs = self._obs.copy()
        prev_occ_rows = self._slot_row.copy()
        last_speed = self._slot_speed.copy()
        if actions is not None:
            self._apply_actions(self.check_actions(actions))
        self._advance(control=True)
        n = self.n_slots
        rewards = np.zeros(n)
        dones = np.zeros(n, dtype=bool)
        # empty slots close their dummy episode every step (one shared zero array: cheap to pickle)
        was_empty = prev_occ_rows < 0
        dones[was_empty] = True
        empty_obs = self._empty_obs
        infos: list[dict[str, Any]] = [{"terminal_observation": empty_obs} if e else {} for e in was_empty.tolist()]
        # vehicles that left the network this step
        left_slots: list[int] = []
        for row in self._arrived_rows:
            slot = self._slot_of_row.pop(row, None)
            if slot is not None:
                left_slots.append(slot)
                self._slot_row[slot] = -1
        # own rewards of the slot vehicles still present
        cur = self._current
        idx_of_row = cur["idx_of_row"]
        stay = np.flatnonzero((prev_occ_rows >= 0) & (self._slot_row >= 0))
        idx = idx_of_row[self._slot_row[stay]]
        own_stay = individual_reward(self.reward_config, cur["speed"][idx], cur["emission"][idx], cur["accel"][idx])
        # a leaving vehicle: its last speed, no more emission or acceleration
        left = np.array(left_slots, dtype=np.int64)
        own_left = individual_reward(self.reward_config, last_speed[left], np.zeros(len(left)), np.zeros(len(left)))
        slots = np.concatenate([stay, left])
        own = np.concatenate([own_stay, own_left])
        shared, _ = share_rewards(self.reward_config, own, self._rng)
        rewards[slots] = shared
        self._slot_return[slots] += shared
        self._slot_len[slots] += 1
        wall = round(time.time() - self._wall_start, 6)
        for k in left_slots:
            dones[k] = True
            infos[k]["terminal_observation"] = prev_obs[k]
            infos[k]["episode"] = {"r": float(self._slot_return[k]), "l": int(self._slot_len[k]), "t": wall}
        # free slots go to waiting AVs (new departures)
        self._assign_free_slots()
        self._read_slots()
        # horizon or gridlock: truncate every active slot, restart
        n_veh = len(cur["speed"])
        gridlock = n_veh > GRIDLOCK_VEHICLES and float(np.mean(cur["speed"])) < GRIDLOCK_SPEED
        if self._time >= self.horizon - 1e-9 or gridlock:
            active = np.flatnonzero(self._slot_row >= 0)
            for k in active.tolist():
                if dones[k]:  # a slot that just got a new vehicle: its dummy episode already closed
                    pass
                dones[k] = True
                infos[k]["terminal_observation"] = self._obs[k].copy()
                infos[k]["TimeLimit.truncated"] = True
                if self._slot_len[k] > 0:
                    infos[k]["episode"] = {"r": float(self._slot_return[k]), "l": int(self._slot_len[k]), "t": wall}
            metrics = self.metrics_recorder.finish(self._time, gridlock=gridlock)
            self.last_metrics = metrics
            infos[0]["sim_episode"] = metrics
            if self.auto_restart:
                self._start_episode()
            else:
                self.finished = True
        return self._obs.copy(), rewards.astype(np.float32), dones, infos

    # -- controller loop (evaluation) --------------------------------------------------------------------
    def observations(self) -> np.ndarray:
        """Current slot observations (a copy)."""
        return self._obs.copy()

    @property
    def time(self) -> float:
        """Current simulation time (s)."""
        return self._time

    def metrics(self) -> EpisodeMetrics | None:
        """Metrics of the last finished sim episode (``None`` before the first one ends)."""
        return self.last_metrics

    def current_metrics(self) -> EpisodeMetrics:
        """Metrics of the running sim episode so far."""
        return self.metrics_recorder.finish(self._time, gridlock=False, final=False)

    def __repr__(self) -> str:
        return f"SlotSimulation(n_slots={self.n_slots}, horizon={self.horizon:g}, seed={self.seed}, sim_index={self.sim_index})"

    # -- sampler state (resume) and fault recovery ----------------------------------------------------------
    def get_state(self) -> dict[str, Any]:
        """Picklable sampler state: RNG states, episode counter, excluded scenarios, current scenario.

        The SUMO state of the running episode is not part of it: :meth:`set_state` followed by
        :meth:`reset` starts the *next* scenario of the sequence in a fresh SUMO episode.
        """
        return {
            "seed": self.seed,
            "sim_index": self.sim_index,
            "sampler_rng": self._sampler_rng.bit_generator.state,
            "reward_rng": self._rng.bit_generator.state,
            "episode": self._episode,
            "excluded_scenarios": sorted(self.excluded_scenarios, key=repr),
            "scenario_key": self.scenario_key,
            "scenario_name": self.scenario_name,
            "episode_seed": getattr(self, "episode_seed", None),
        }

    def set_state(self, state: dict[str, Any]) -> None:
        """Restore a :meth:`get_state` state (the next episode draws the next scenario of the sequence).

        :param state: the state
        """
        self.seed = int(state["seed"])
        self._sampler_rng = np.random.default_rng([self.seed, self.sim_index, 1])
        self._sampler_rng.bit_generator.state = state["sampler_rng"]
        self._rng = np.random.default_rng([self.seed, self.sim_index])
        self._rng.bit_generator.state = state["reward_rng"]
        self._episode = int(state["episode"])
        self.excluded_scenarios = set(state["excluded_scenarios"])
        self.scenario_key = state.get("scenario_key")
        self.scenario_name = state.get("scenario_name")

    def restart_episode(self) -> np.ndarray:
        """After a SUMO failure: close SUMO and start the next scenario in a fresh SUMO instance.

        :return: slot observations of the new episode
        """
        self.close()
        self._start_episode()
        return self._obs.copy()


DESTINATION_NAMES = DESTINATIONS
