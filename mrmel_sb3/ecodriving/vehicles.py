"""The vehicle state table of one sim episode: a row per vehicle, numpy columns, one read per step.

Every vehicle that departs gets the next row (rows are never reused within an episode), with its static
attributes cached per vType and route (AV or human, electric, length, min gap, age, vehicle class, fuel,
emission class, MOVES type, exit). :meth:`VehicleTable.read` reads the dynamic state of every vehicle in the network
once per step — speed, lane, lane position and, when the emission model wants it, SUMO's CO2 rate — with
libsumo's per-vehicle getters (subscriptions through TraCI for ``sumo-gui``) and returns it as a
:class:`VehicleState` of aligned arrays.

SUMO sentinels never leave this module: libsumo returns values such as a speed of ``-1.07e9`` for a
vehicle caught in a collision teleport, and an unknown lane id for a vehicle between lanes. A reading that
is non-finite or out of the physical range (:data:`MAX_SPEED`, :data:`MAX_CO2_RATE`) is replaced by the
vehicle's previous value (speed; zero CO2) and counted in :attr:`VehicleState.n_sentinels`, which the
simulation books as a fault of the step.
"""

from __future__ import annotations

import operator
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from mrmel_sb3.ecodriving.network import _APPROACH_EDGE, _EXIT_EDGE, NetTables, exit_code

# libsumo / TraCI variable ids (traci.constants), fixed by the TraCI protocol
VAR_SPEED = 0x40
VAR_LANE_ID = 0x51
VAR_LANEPOSITION = 0x56
VAR_CO2EMISSION = 0x60
VAR_LEADER = 0x68
VAR_SPEED_WITHOUT_TRACI = 0xB1

#: A speed outside ``[-1, MAX_SPEED]`` m/s is a sentinel (SUMO's own limit is far below).
MAX_SPEED = 100.0
#: A CO2 rate above this (mg/s) is a sentinel (a heavy truck at full load emits about 60,000 mg/s).
MAX_CO2_RATE = 1e6

_GET_SPEED = operator.itemgetter(VAR_SPEED)
_GET_LANE = operator.itemgetter(VAR_LANE_ID)
_GET_POS = operator.itemgetter(VAR_LANEPOSITION)
_GET_CO2 = operator.itemgetter(VAR_CO2EMISSION)

#: Per-row columns: name -> (fill value, dtype).
_COLUMNS: dict[str, tuple[Any, Any]] = {
    "is_av": (False, bool),
    "electric": (False, bool),
    "length": (5.0, np.float64),
    "min_gap": (2.5, np.float64),
    "age": (0.0, np.float64),
    "vclass": ("", object),
    "fuel": ("", object),
    "emclass": ("", object),
    "moves_type": (0, np.int64),  # MOVES source type, 0 when the vType has none (derived from the class)
    "prev_speed": (np.nan, np.float64),
    "exit_code": (0, np.int64),
    "default_link": (-1, np.int64),
    "slot": (-1, np.int64),  # slot of the vehicle, -1 when it has none
    "ever_uncontrolled": (False, bool),  # an AV that was in the control region without a slot
}


def _resolve_vtype(vtypes: dict[str, Any], type_id: str) -> Any:
    info = vtypes.get(type_id)
    if info is None:  # e.g. "av_x@vehicle" copies SUMO makes of a vType
        info = vtypes.get(type_id.split("@", 1)[0])
    return info


@dataclass
class VehicleState:
    """Dynamic state of every vehicle in the network after one step (aligned arrays).

    :param rows: vehicle rows
    :param speed: speeds (m/s)
    :param lanes: lane codes (-1: unknown lane)
    :param pos: lane positions (m)
    :param accel: realised accelerations over the step (m/s², 0 on a vehicle's first step)
    :param sumo_co2: SUMO's CO2 rate (mg/s) when read, else ``None``
    :param idx_of_row: row -> index into these arrays (-1 for vehicles not in the network)
    :param vals: subscription results per vehicle (TraCI path only)
    :param n_sentinels: readings replaced because they were sentinel values
    """

    rows: np.ndarray
    speed: np.ndarray
    lanes: np.ndarray
    pos: np.ndarray
    accel: np.ndarray
    sumo_co2: np.ndarray | None
    idx_of_row: np.ndarray
    vals: list[dict[int, Any]] | None = None
    n_sentinels: int = 0

    def __len__(self) -> int:
        return len(self.rows)


class VehicleTable:
    """Rows of the vehicles of one sim episode (see the module docstring).

    :param sumo: the libsumo module (or traci for ``sumo-gui``)
    :param tables: lookup tables of the network
    :param vtypes: vType id -> :class:`~mrmel_sb3.ecodriving.builder.VTypeInfo` of the built scenario
    :param step_length: SUMO step (s), for the realised acceleration
    :param read_co2: read SUMO's CO2 rate every step
    :param use_getters: read libsumo state with per-vehicle getters (``False``: subscriptions; same values)
    """

    # the per-row columns of ``_COLUMNS``, created (and grown) by ``_grow``
    is_av: np.ndarray
    electric: np.ndarray
    length: np.ndarray
    min_gap: np.ndarray
    age: np.ndarray
    vclass: np.ndarray
    fuel: np.ndarray
    emclass: np.ndarray
    moves_type: np.ndarray
    prev_speed: np.ndarray
    exit_code: np.ndarray
    default_link: np.ndarray
    slot: np.ndarray
    ever_uncontrolled: np.ndarray

    def __init__(
        self,
        sumo: Any,
        tables: NetTables,
        vtypes: dict[str, Any],
        step_length: float,
        read_co2: bool,
        use_getters: bool = True,
    ) -> None:
        self.sumo = sumo
        self.tables = tables
        self.vtypes = vtypes
        self.step_length = float(step_length)
        self.read_co2 = bool(read_co2)
        # libsumo: per-vehicle getters of its C module instead of subscriptions (SUMO evaluates subscriptions
        # inside simulationStep and libsumo builds a dict per vehicle: measured ~1.6x the cost of the getters);
        # TraCI (sumo-gui) keeps the subscriptions (one round trip per step)
        self.native = getattr(sumo, "_libsumo", None) if use_getters else None
        self.base_vars = [VAR_SPEED, VAR_LANE_ID, VAR_LANEPOSITION] + ([VAR_CO2EMISSION] if read_co2 else [])
        self.row_of: dict[str, int] = {}  # vehicles in the network
        self.ids: list[str] = []  # id of every row
        self.route_of_row: list[tuple[str, str, int]] = []  # (approach, exit, default TL link) of every row
        self._vtype_cache: dict[str, tuple] = {}
        self._route_cache: dict[str, tuple[str, str, int]] = {}
        self._alive_ids: list[str] = []
        self._alive_rows = np.zeros(0, dtype=np.int64)
        self._alive_dirty = False
        self.n_rows = 0
        self._cap = 0
        self._grow(1024)

    def _grow(self, need: int) -> None:
        if need <= self._cap:
            return
        cap = max(need, 2 * self._cap)
        for name, (fill, dtype) in _COLUMNS.items():
            out = np.full(cap, fill, dtype=dtype)
            old = self.__dict__.get(name)
            if old is not None:
                out[: len(old)] = old
            setattr(self, name, out)
        self._cap = cap

    # -- departures and arrivals ------------------------------------------------------------------------
    def add(self, vid: str) -> int:
        """Register a vehicle that departed this step.

        :param vid: SUMO vehicle id
        :return: its row
        """
        sumo = self.sumo
        row = self.n_rows
        self.n_rows += 1
        self._grow(self.n_rows)
        self.row_of[vid] = row
        self.ids.append(vid)
        type_id = sumo.vehicle.getTypeID(vid)
        cached = self._vtype_cache.get(type_id)
        if cached is None:
            info = _resolve_vtype(self.vtypes, type_id)
            if info is None:  # a vType unknown to the builder: treat by its id prefix
                cached = (type_id.startswith("av"), False, 5.0, 2.5, 0.0, "passenger", "gasoline", "", 0)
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
                    int(getattr(info, "moves_type", None) or 0),
                )
            self._vtype_cache[type_id] = cached
        (
            self.is_av[row],
            self.electric[row],
            self.length[row],
            self.min_gap[row],
            self.age[row],
            self.vclass[row],
            self.fuel[row],
            self.emclass[row],
            self.moves_type[row],
        ) = cached
        route_id = sumo.vehicle.getRouteID(vid)
        route = self._route_cache.get(route_id)
        if route is None:
            approach, exit_ = "", ""
            for edge in sumo.vehicle.getRoute(vid):
                if m := _APPROACH_EDGE.match(edge):
                    approach = m.group(1)
                if m := _EXIT_EDGE.match(edge):
                    exit_ = m.group(1)
            route = (approach, exit_, self.tables.approach_link.get((approach, exit_), 0))
            self._route_cache[route_id] = route
        self.route_of_row.append(route)
        self.exit_code[row] = exit_code(route[1])
        self.default_link[row] = route[2]
        if self.native is None:
            sumo.vehicle.subscribe(vid, self.base_vars)
        self._alive_dirty = True
        return row

    def remove(self, vid: str) -> int | None:
        """Unregister a vehicle that arrived this step.

        :param vid: SUMO vehicle id
        :return: its row (``None`` for a vehicle that was never registered)
        """
        row = self.row_of.pop(vid, None)
        if row is not None:
            self._alive_dirty = True
        return row

    # -- state ---------------------------------------------------------------------------------------------
    def read(self) -> VehicleState:
        """Read the state of every vehicle in the network (see the module docstring for sentinels)."""
        native = self.native
        sumo_co2 = None
        vals = None
        if native is not None:
            # the vehicles in the network in SUMO's (sorted) order, rebuilt on changes only
            if self._alive_dirty:
                self._alive_ids = sorted(self.row_of)
                self._alive_rows = np.fromiter(
                    map(self.row_of.__getitem__, self._alive_ids), dtype=np.int64, count=len(self._alive_ids)
                )
                self._alive_dirty = False
            ids = self._alive_ids
            n = len(ids)
            rows = self._alive_rows
            speed = np.fromiter(map(native.vehicle_getSpeed, ids), dtype=np.float64, count=n)
            lanes = np.fromiter(
                map(self.tables.lane_code.__getitem__, map(native.vehicle_getLaneID, ids)), dtype=np.int64, count=n
            )
            pos = np.fromiter(map(native.vehicle_getLanePosition, ids), dtype=np.float64, count=n)
            if self.read_co2:
                sumo_co2 = np.fromiter(map(native.vehicle_getCO2Emission, ids), dtype=np.float64, count=n)
        else:
            res = self.sumo.vehicle.getAllSubscriptionResults()
            n = len(res)
            vals = list(res.values())
            rows = np.fromiter(map(self.row_of.__getitem__, res), dtype=np.int64, count=n)
            speed = np.fromiter(map(_GET_SPEED, vals), dtype=np.float64, count=n)
            lanes = np.fromiter(map(self.tables.lane_code.__getitem__, map(_GET_LANE, vals)), dtype=np.int64, count=n)
            pos = np.fromiter(map(_GET_POS, vals), dtype=np.float64, count=n)
            if self.read_co2:
                sumo_co2 = np.fromiter(map(_GET_CO2, vals), dtype=np.float64, count=n)
        prev = self.prev_speed[rows]
        n_bad = 0
        bad = ~((speed >= -1.0) & (speed <= MAX_SPEED)) | ~np.isfinite(pos)  # NaN fails both comparisons
        if bad.any():
            n_bad += int(bad.sum())
            speed = np.where(bad, np.nan_to_num(prev, nan=0.0), speed)
            pos = np.where(np.isfinite(pos), pos, 0.0)
            lanes = np.where(bad, -1, lanes)
        if sumo_co2 is not None:
            bad_co2 = ~((sumo_co2 >= 0.0) & (sumo_co2 <= MAX_CO2_RATE))
            if bad_co2.any():
                n_bad += int((bad_co2 & ~bad).sum())
                sumo_co2 = np.where(bad_co2, 0.0, sumo_co2)
        speed = np.maximum(speed, 0.0)  # SUMO may report -0.0... or a tiny negative after a collision
        accel = (speed - prev) / self.step_length
        accel[np.isnan(prev)] = 0.0  # first step of a vehicle
        self.prev_speed[rows] = speed
        idx_of_row = np.full(self.n_rows, -1, dtype=np.int64)
        idx_of_row[rows] = np.arange(n)
        return VehicleState(rows, speed, lanes, pos, accel, sumo_co2, idx_of_row, vals, n_bad)

    def map_ids(self, fn: Callable[[str], Any], rows: np.ndarray) -> list[Any]:
        """``fn(id)`` for the vehicles of some rows (e.g. a libsumo getter).

        :param fn: function of a vehicle id
        :param rows: vehicle rows
        """
        ids = self.ids
        return [fn(ids[r]) for r in rows.tolist()]
