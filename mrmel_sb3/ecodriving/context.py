"""Scenario context: everything that describes one signalised intersection scenario.

A :class:`ScenarioContext` holds the MRMEL paper's context features — geometry of 3 or 4 approaches
(lanes, length, speed limit, grade), the full static signal plan, demand and turn shares, AV penetration,
weather and the vehicle mix — as a validated, frozen, JSON-able dataclass with a stable content hash.
It knows nothing of SUMO: :mod:`mrmel_sb3.ecodriving.builder` turns it into SUMO files.

Conventions (shared with IntersectionZoo):

- approaches are named ``"A"``..``"D"`` clockwise, A north of the central junction ``TL``, B east, C south,
  D west; approach X is the incoming edge ``X2TL``, its exit is ``TL2X``;
- ``grade`` is rise over run *in the direction of travel towards* ``TL`` (positive = uphill);
- the signal plan is a SUMO static program: one state character per *link*; :class:`SignalLink` says which
  approach, lane and movement each link index controls.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any

#: Approach names. Generated networks use the first four, clockwise from north; imported IntersectionZoo
#: Peak-hour factor turning AADT into veh/h (IntersectionZoo; 0.055 for off-peak).
PEAK_FACTOR = 0.084
#: Demand cap (veh/h/lane), as in IntersectionZoo.
DEMAND_CAP = 900.0
#: networks have up to six legs (``A``..``F``); ``G`` and ``H`` leave room for larger ones.
APPROACH_NAMES: tuple[str, ...] = ("A", "B", "C", "D", "E", "F", "G", "H")
#: Approaches of generated networks (:mod:`~mrmel_sb3.ecodriving.builder`), clockwise from north.
GENERATED_APPROACH_NAMES: tuple[str, ...] = ("A", "B", "C", "D")
#: Number of approaches with lanes a context may have (IntersectionZoo has 2 to 5; generated: 3 or 4).
APPROACHES_RANGE = (1, len(APPROACH_NAMES))
#: Movements of a link: right, straight, left, turnaround, partial right, partial left (SUMO ``dir``).
DIRECTIONS: tuple[str, ...] = ("r", "s", "l", "t", "R", "L")
#: SUMO signal state characters.
SIGNAL_STATES = frozenset("rRyYgGsuoO")
#: States in which a vehicle may pass (major/minor green, signal off).
GREEN_STATES = frozenset("gGoO")
YELLOW_STATES = frozenset("yY")
#: Vehicle classes of the mix (SUMO vClass names).
VEHICLE_CLASSES: tuple[str, ...] = ("passenger", "delivery", "truck", "bus")
#: Combustion fuels of the mix; electric vehicles are set by ``electric_share``.
FUELS: dict[str, tuple[str, ...]] = {
    "passenger": ("gasoline", "diesel"),
    "delivery": ("gasoline", "diesel"),
    "truck": ("diesel",),
    "bus": ("diesel",),
}

# Validated ranges. The profiles sample the dataset's ranges (e.g. lane length 50-700 m); the validator is
# wider so that scaled-down test scenarios and unusual dataset networks fit.
LANES_RANGE = (1, 6)  # the profiles sample 1-4; IntersectionZoo has a few 5- and 6-lane approaches
LENGTH_RANGE = (20.0, 1000.0)  # m
SPEED_RANGE = (1.0, 45.0)  # m/s
GRADE_RANGE = (-0.2, 0.2)  # rise / run
DEMAND_RANGE = (0.0, 1800.0)  # veh/h/lane (1800 ~ saturation flow)
DURATION_RANGE = (0.1, 300.0)  # s per phase
CYCLE_MAX = 600.0  # s
TEMPERATURE_RANGE = (-40.0, 55.0)  # degC
HUMIDITY_RANGE = (0.0, 100.0)  # %
AGE_RANGE = (0, 40)  # years
MAX_LINKS = 64

# Turn shares of IntersectionZoo: right, straight, left.
DEFAULT_TURN_SHARES = (0.1, 0.8, 0.1)
#: How an approach's traffic is split over its exits (see :meth:`ScenarioContext.exit_shares`):
#: ``"intersectionzoo"`` orders the exits by letter as IntersectionZoo does, ``"sumo_direction"`` by SUMO's
#: right / straight / left labels of the links.
TURN_RULES: tuple[str, ...] = ("intersectionzoo", "sumo_direction")
#: Human drivers: ``"intersectionzoo"``: one vType per trip from IntersectionZoo's calibrated IDM tables, by
#: MOVES type; ``"lognormal"``: a few sampled drivers per vehicle category around the passenger-car values.
DRIVERS: tuple[str, ...] = ("intersectionzoo", "lognormal")
#: MOVES source types of the fleet: passenger car, passenger truck, light commercial truck, transit bus.
MOVES_TYPES: tuple[int, ...] = (21, 31, 32, 42)
#: Our vehicle class of each MOVES source type (a passenger truck is a ``passenger`` vehicle).
MOVES_VEHICLE_CLASS: dict[int, str] = {21: "passenger", 31: "passenger", 32: "delivery", 42: "bus"}
#: Model year of a vehicle of age 0 in IntersectionZoo's fleet (its MOVES surrogates span 2009-2019).
MOVES_REFERENCE_YEAR = 2019
_TOL = 1e-6


def _check_range(owner: str, name: str, value: float, bounds: tuple[float, float], unit: str = "") -> None:
    low, high = bounds
    if not isinstance(value, int | float) or isinstance(value, bool) or not math.isfinite(value):
        raise ValueError(f"{owner}: {name}={value!r} is invalid; must be a finite number in [{low}, {high}]{unit}")
    if not low - _TOL <= value <= high + _TOL:
        raise ValueError(f"{owner}: {name}={value!r} is out of range; allowed [{low}, {high}]{unit}")


def _check_int(owner: str, name: str, value: int, bounds: tuple[int, int]) -> None:
    if not isinstance(value, int) or isinstance(value, bool) or not bounds[0] <= value <= bounds[1]:
        raise ValueError(f"{owner}: {name}={value!r} is invalid; allowed integers {bounds[0]}..{bounds[1]}")


def _check_fraction(owner: str, name: str, value: float) -> None:
    _check_range(owner, name, value, (0.0, 1.0))


@dataclass(frozen=True)
class ApproachContext:
    """One incoming approach of the intersection.

    :param name: ``"A"``..``"D"`` (clockwise from north)
    :param lanes: number of lanes at the stop line
    :param length: length of the approach, ghost junction to stop junction (m)
    :param speed_limit: speed limit (m/s)
    :param grade: rise / run in the direction of travel towards the junction (positive = uphill)
    :param demand: arrivals per lane (veh/h/lane), on each lane of ``X2TL``: a turn bay's extra lane at the stop
        line gets none (IntersectionZoo's demand; ``lanes`` then counts one lane more than the demand does)
    """

    name: str
    lanes: int
    length: float
    speed_limit: float
    grade: float = 0.0
    demand: float = 300.0

    def __post_init__(self) -> None:
        if self.name not in APPROACH_NAMES:
            raise ValueError(f"ApproachContext: name={self.name!r} is invalid; allowed {', '.join(APPROACH_NAMES)}")
        owner = f"ApproachContext {self.name}"
        _check_int(owner, "lanes", self.lanes, LANES_RANGE)
        _check_range(owner, "length", self.length, LENGTH_RANGE, " m")
        _check_range(owner, "speed_limit", self.speed_limit, SPEED_RANGE, " m/s")
        _check_range(owner, "grade", self.grade, GRADE_RANGE)
        _check_range(owner, "demand", self.demand, DEMAND_RANGE, " veh/h/lane")

    @property
    def flow(self) -> float:
        """Demand per lane × lanes at the stop line (veh/h); the arrivals of a turn-bay approach are one lane fewer."""
        return self.demand * self.lanes


@dataclass(frozen=True)
class SignalPhase:
    """One phase of the static program.

    :param duration: duration (s)
    :param state: SUMO state string, one character per link index (``rRyYgGsuoO``)
    """

    duration: float
    state: str

    def __post_init__(self) -> None:
        _check_range("SignalPhase", "duration", self.duration, DURATION_RANGE, " s")
        bad = set(self.state) - SIGNAL_STATES
        if not self.state or bad:
            raise ValueError(
                f"SignalPhase: state={self.state!r} is invalid; must be a non-empty string of "
                f"{''.join(sorted(SIGNAL_STATES))}"
            )


@dataclass(frozen=True)
class SignalLink:
    """What one link index of the signal controls: a connection from an approach lane to an exit lane.

    :param approach: incoming approach name
    :param direction: SUMO movement ``r``/``s``/``l``/``t``/``R``/``L``
    :param from_lane: lane index on the approach (0 = rightmost)
    :param to_approach: approach whose exit ``TL2X`` the link leads to
    :param to_lane: lane index on that exit
    """

    approach: str
    direction: str
    from_lane: int
    to_approach: str
    to_lane: int = 0

    def __post_init__(self) -> None:
        for name in ("approach", "to_approach"):
            if getattr(self, name) not in APPROACH_NAMES:
                raise ValueError(
                    f"SignalLink: {name}={getattr(self, name)!r} is invalid; allowed {', '.join(APPROACH_NAMES)}"
                )
        if self.direction not in DIRECTIONS:
            raise ValueError(f"SignalLink: direction={self.direction!r} is invalid; allowed {', '.join(DIRECTIONS)}")
        _check_int("SignalLink", "from_lane", self.from_lane, (0, LANES_RANGE[1] - 1))
        _check_int("SignalLink", "to_lane", self.to_lane, (0, 2 * LANES_RANGE[1]))


@dataclass(frozen=True)
class SignalPlan:
    """Static signal program of the central junction ``TL``.

    SUMO semantics: phase 0 starts at simulation times ``offset + k * cycle`` (see :meth:`phase_at`).

    :param phases: phases in program order
    :param links: what each link index controls (``len(links)`` = length of every state string)
    :param offset: program offset (s), in ``[0, cycle)``
    """

    phases: tuple[SignalPhase, ...]
    links: tuple[SignalLink, ...]
    offset: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "phases", tuple(self.phases))
        object.__setattr__(self, "links", tuple(self.links))
        if not self.phases:
            raise ValueError("SignalPlan: phases=() is invalid; a program needs at least one phase")
        if not 1 <= len(self.links) <= MAX_LINKS:
            raise ValueError(f"SignalPlan: links has {len(self.links)} entries; allowed 1..{MAX_LINKS}")
        for i, phase in enumerate(self.phases):
            if len(phase.state) != len(self.links):
                raise ValueError(
                    f"SignalPlan: phases[{i}].state has {len(phase.state)} characters; must equal the number of "
                    f"links ({len(self.links)})"
                )
        if self.cycle > CYCLE_MAX:
            raise ValueError(f"SignalPlan: cycle={self.cycle} s is out of range; allowed up to {CYCLE_MAX} s")
        _check_range("SignalPlan", "offset", self.offset, (0.0, self.cycle))
        if self.offset >= self.cycle:
            raise ValueError(f"SignalPlan: offset={self.offset} is out of range; allowed [0, cycle={self.cycle})")

    @property
    def cycle(self) -> float:
        """Cycle length (s): sum of the phase durations."""
        return float(sum(p.duration for p in self.phases))

    def link_indices(self, approach: str, direction: str | None = None) -> tuple[int, ...]:
        """Link indices of an approach (optionally of one movement).

        :param approach: approach name
        :param direction: ``"r"``, ``"s"``, ``"l"``... or ``None`` for all movements
        :return: link indices
        """
        return tuple(
            i
            for i, link in enumerate(self.links)
            if link.approach == approach and (direction is None or link.direction == direction)
        )

    def _time_where(self, approach: str, direction: str | None, states: frozenset[str]) -> float:
        idx = self.link_indices(approach, direction)
        return float(sum(p.duration for p in self.phases if any(p.state[i] in states for i in idx)))

    def green_time(self, approach: str, direction: str | None = None) -> float:
        """Time per cycle (s) during which at least one link of the approach (movement) shows green.

        :param approach: approach name
        :param direction: restrict to one movement, ``None`` for any
        """
        return self._time_where(approach, direction, GREEN_STATES)

    def yellow_time(self, approach: str, direction: str | None = None) -> float:
        """Time per cycle (s) with yellow and no green on the approach (movement).

        :param approach: approach name
        :param direction: restrict to one movement, ``None`` for any
        """
        idx = self.link_indices(approach, direction)
        return float(
            sum(
                p.duration
                for p in self.phases
                if any(p.state[i] in YELLOW_STATES for i in idx) and not any(p.state[i] in GREEN_STATES for i in idx)
            )
        )

    def red_time(self, approach: str, direction: str | None = None) -> float:
        """Time per cycle (s) that is neither green nor yellow: ``cycle - green - yellow``.

        :param approach: approach name
        :param direction: restrict to one movement, ``None`` for any
        """
        return self.cycle - self.green_time(approach, direction) - self.yellow_time(approach, direction)

    def phase_at(self, time: float) -> tuple[int, float]:
        """Phase index shown at a simulation time, and the time left until it changes.

        SUMO's static program is at program time ``(time - offset) mod cycle`` at simulation time ``time``
        (checked against SUMO 1.28 in the tests). At a switching instant SUMO still reports the ending phase
        with 0 s left, and so does this method.

        :param time: simulation time (s)
        :return: ``(phase index, seconds until the next phase)``
        """
        t = (time - self.offset) % self.cycle
        if t < 1e-9 and time > 0:  # a switching instant: SUMO still shows the ending phase, 0 s left
            return len(self.phases) - 1, 0.0
        start = 0.0
        for i, phase in enumerate(self.phases):
            end = start + phase.duration
            if t <= end + 1e-9:
                return i, max(end - t, 0.0)
            start = end
        return len(self.phases) - 1, 0.0  # t == cycle up to rounding


@dataclass(frozen=True)
class VehicleMixEntry:
    """One vehicle category of the fleet.

    :param vehicle_class: SUMO vClass, one of ``passenger``, ``delivery``, ``truck``, ``bus``
    :param fuel: ``gasoline`` or ``diesel`` (trucks and buses: ``diesel``); electric vehicles come from
        :attr:`ScenarioContext.electric_share`
    :param age: vehicle age in years (sets the emission standard)
    :param share: share of the fleet (shares of a mix sum to 1)
    :param moves_type: MOVES source type (21, 31, 32, 42) of IntersectionZoo's fleet; it then sets the NeuralMOVES
        surrogate, the HBEFA class and, with IntersectionZoo's drivers, the IDM table and the length.
        ``vehicle_class`` must be its class (:data:`MOVES_VEHICLE_CLASS`); a transit bus may be ``gasoline``.
        ``None``: derived from the vehicle class (``passenger`` 21, ``delivery`` and ``truck`` 32, ``bus`` 42)
    """

    vehicle_class: str = "passenger"
    fuel: str = "gasoline"
    age: int = 8
    share: float = 1.0
    moves_type: int | None = None

    def __post_init__(self) -> None:
        if self.vehicle_class not in VEHICLE_CLASSES:
            raise ValueError(
                f"VehicleMixEntry: vehicle_class={self.vehicle_class!r} is invalid; allowed "
                f"{', '.join(VEHICLE_CLASSES)}"
            )
        allowed = FUELS[self.vehicle_class]
        if self.moves_type is not None:
            if self.moves_type not in MOVES_TYPES or isinstance(self.moves_type, bool):
                raise ValueError(
                    f"VehicleMixEntry: moves_type={self.moves_type!r} is invalid; allowed None or {MOVES_TYPES}"
                )
            if MOVES_VEHICLE_CLASS[self.moves_type] != self.vehicle_class:
                raise ValueError(
                    f"VehicleMixEntry: moves_type={self.moves_type} is a {MOVES_VEHICLE_CLASS[self.moves_type]}; "
                    f"vehicle_class={self.vehicle_class!r} does not match"
                )
            allowed = ("gasoline", "diesel")  # IntersectionZoo's fleet has a few gasoline transit buses
        if self.fuel not in allowed:
            raise ValueError(
                f"VehicleMixEntry: fuel={self.fuel!r} is invalid for {self.vehicle_class}; allowed {', '.join(allowed)}"
            )
        _check_int("VehicleMixEntry", "age", self.age, AGE_RANGE)
        _check_range("VehicleMixEntry", "share", self.share, (0.0, 1.0))
        if self.share <= 0.0:
            raise ValueError(f"VehicleMixEntry: share={self.share!r} is invalid; must be in (0, 1]")


DEFAULT_VEHICLE_MIX: tuple[VehicleMixEntry, ...] = (VehicleMixEntry("passenger", "gasoline", 8, 1.0),)


#: Model year = REFERENCE_YEAR - age, for the emission standard.
REFERENCE_YEAR = 2024

# --- emission classes (SUMO names, no SUMO needed to compute them) -----------------------------------

_EURO_CARS = ((2020, "6d"), (2015, "6ab"), (2011, "5"), (2006, "4"), (2001, "3"), (1997, "2"), (0, "1"))
_EURO_HEAVY = ((2014, "VI_A-C"), (2009, "V_SCR"), (2006, "IV_SCR"), (2001, "III"), (1996, "II"), (0, "I"))


def emission_class(
    vehicle_class: str, fuel: str, age: int, electric: bool = False, moves_type: int | None = None
) -> str:
    """SUMO (HBEFA 4) emission class of a vehicle category.

    The model year is ``REFERENCE_YEAR - age`` (``MOVES_REFERENCE_YEAR - age`` for a vehicle of
    IntersectionZoo's fleet, whose ages count from 2019); the Euro standard is the one in force for new
    vehicles that year. Electric vehicles get SUMO's ``Zero`` class. A MOVES source type maps to the nearest
    HBEFA 4 class by kind and mass: 21 passenger car → ``PC``; 31 passenger truck (SUVs, pick-ups, minivans)
    → light commercial vehicle ``LCV_..._N1-II`` (1305-1760 kg); 32 light commercial truck → ``LCV_..._N1-III``
    (1760-3500 kg); 42 transit bus → ``UBus_Std_gt15-18t`` (HBEFA has no gasoline bus: a gasoline transit bus
    gets the diesel bus class).

    :param vehicle_class: ``passenger``, ``delivery``, ``truck`` or ``bus``
    :param fuel: ``gasoline`` or ``diesel``
    :param age: vehicle age (years)
    :param electric: battery-electric vehicle
    :param moves_type: MOVES source type of IntersectionZoo's fleet (``None``: by the vehicle class)
    :return: emission class name accepted by SUMO 1.28
    """
    VehicleMixEntry(vehicle_class, fuel, age, 1.0, moves_type)  # validates the category
    if electric:
        return "Zero"
    if moves_type is not None:
        year = MOVES_REFERENCE_YEAR - age
        petrol = "petrol" if fuel == "gasoline" else "diesel"
        if moves_type == 42:
            return f"HBEFA4/UBus_Std_gt15-18t_Euro-{next(e for y, e in _EURO_HEAVY if year >= y)}"
        euro = next(e for y, e in _EURO_CARS if year >= y)
        if moves_type == 21:
            return f"HBEFA4/PC_{petrol}_Euro-{euro}"
        return f"HBEFA4/LCV_{petrol}_{'N1-II' if moves_type == 31 else 'N1-III'}_Euro-{euro}"
    year = REFERENCE_YEAR - age
    if vehicle_class in ("passenger", "delivery"):
        euro = next(e for y, e in _EURO_CARS if year >= y)
        petrol = "petrol" if fuel == "gasoline" else "diesel"
        if vehicle_class == "passenger":
            return f"HBEFA4/PC_{petrol}_Euro-{euro}"
        return f"HBEFA4/LCV_{petrol}_M+N1-I_Euro-{euro}"
    euro = next(e for y, e in _EURO_HEAVY if year >= y)
    if vehicle_class == "truck":
        return f"HBEFA4/RT_gt14-20t_Euro-{euro}"
    return f"HBEFA4/UBus_Std_gt15-18t_Euro-{euro}"


@dataclass(frozen=True)
class ScenarioContext:
    """All context features of one intersection scenario.

    :param name: scenario name (free text, e.g. ``"salt-lake-city/5"``)
    :param approaches: 3 or 4 approaches, sorted by name
    :param signal: static signal plan of ``TL``
    :param turn_shares: shares of (right, straight, left) destinations, summing to 1; a movement that does
        not exist at an approach has its share spread over the others
    :param penetration: AV penetration rate in [0, 1] (each vehicle is an AV with this probability)
    :param temperature: air temperature (degC)
    :param humidity: relative humidity (%)
    :param vehicle_mix: fleet composition (shares sum to 1)
    :param electric_share: share of electric vehicles in [0, 1], drawn on top of the mix
    :param net_file: a ready SUMO network used as-is (IntersectionZoo) instead of building one
    :param city: dataset city, when imported
    :param intersection_id: dataset intersection id, when imported
    :param latitude: latitude of the intersection (deg), when known
    :param longitude: longitude of the intersection (deg), when known
    :param task_approach: the IntersectionZoo task's approach: only this approach gets inflow, the others
        stay empty (``None``: every approach gets its demand, the whole intersection at once)
    :param turn_rule: how an approach's traffic is split over its exits, one of :data:`TURN_RULES`
        (see :meth:`exit_shares`); IntersectionZoo datasets default to ``"intersectionzoo"``
    :param drivers: human drivers, one of :data:`DRIVERS`; IntersectionZoo datasets default to
        ``"intersectionzoo"`` (per-trip vTypes from its calibrated tables, the AV vType as its ``RL_VEHICLE``)
    """

    name: str
    approaches: tuple[ApproachContext, ...]
    signal: SignalPlan
    turn_shares: tuple[float, float, float] = DEFAULT_TURN_SHARES
    penetration: float = 0.0
    temperature: float = 20.0
    humidity: float = 50.0
    vehicle_mix: tuple[VehicleMixEntry, ...] = DEFAULT_VEHICLE_MIX
    electric_share: float = 0.0
    net_file: str | None = None
    city: str | None = None
    intersection_id: str | None = None
    latitude: float | None = None
    longitude: float | None = None
    task_approach: str | None = None
    turn_rule: str = "sumo_direction"
    drivers: str = "lognormal"
    _index: dict[str, ApproachContext] = field(init=False, repr=False, compare=False, hash=False)

    def __post_init__(self) -> None:
        for name in ("approaches", "vehicle_mix", "turn_shares"):
            object.__setattr__(self, name, tuple(getattr(self, name)))
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"ScenarioContext: name={self.name!r} is invalid; must be a non-empty string")
        owner = f"ScenarioContext {self.name!r}"
        for key, kind, items in (
            ("approaches", ApproachContext, self.approaches),
            ("vehicle_mix", VehicleMixEntry, self.vehicle_mix),
        ):
            for i, item in enumerate(items):
                if not isinstance(item, kind):
                    raise ValueError(f"{owner}: {key}[{i}] is a {type(item).__name__}; expected {kind.__name__}")
        if not isinstance(self.signal, SignalPlan):
            raise ValueError(f"{owner}: signal is a {type(self.signal).__name__}; expected SignalPlan")
        names = [a.name for a in self.approaches]
        low, high = APPROACHES_RANGE
        if not low <= len(names) <= high:
            raise ValueError(f"{owner}: approaches has {len(names)} entries ({names}); allowed {low} to {high}")
        if names != sorted(set(names)):
            raise ValueError(f"{owner}: approaches names={names} are invalid; must be unique and sorted")
        object.__setattr__(self, "_index", {a.name: a for a in self.approaches})
        if self.task_approach is not None and self.task_approach not in self._index:
            raise ValueError(
                f"{owner}: task_approach={self.task_approach!r} is not an approach; allowed None or {', '.join(names)}"
            )
        self._check_links(owner)
        if len(self.turn_shares) != 3 or any(
            not isinstance(s, int | float) or not math.isfinite(s) or s < 0 for s in self.turn_shares
        ):
            raise ValueError(f"{owner}: turn_shares={self.turn_shares!r} is invalid; must be 3 numbers >= 0")
        if abs(sum(self.turn_shares) - 1.0) > 1e-6:
            raise ValueError(
                f"{owner}: turn_shares={self.turn_shares!r} is invalid; (right, straight, left) must sum to 1"
            )
        _check_fraction(owner, "penetration", self.penetration)
        _check_range(owner, "temperature", self.temperature, TEMPERATURE_RANGE, " degC")
        _check_range(owner, "humidity", self.humidity, HUMIDITY_RANGE, " %")
        _check_fraction(owner, "electric_share", self.electric_share)
        if not self.vehicle_mix:
            raise ValueError(f"{owner}: vehicle_mix=() is invalid; needs at least one entry")
        if abs(sum(e.share for e in self.vehicle_mix) - 1.0) > 1e-6:
            raise ValueError(
                f"{owner}: vehicle_mix shares sum to {sum(e.share for e in self.vehicle_mix):.6g}; must sum to 1"
            )
        keys = [(e.vehicle_class, e.fuel, e.age, e.moves_type) for e in self.vehicle_mix]
        if len(set(keys)) != len(keys):
            raise ValueError(
                f"{owner}: vehicle_mix has duplicate (vehicle_class, fuel, age, moves_type) entries; merge them"
            )
        if self.turn_rule not in TURN_RULES:
            raise ValueError(f"{owner}: turn_rule={self.turn_rule!r} is invalid; allowed {', '.join(TURN_RULES)}")
        if self.drivers not in DRIVERS:
            raise ValueError(f"{owner}: drivers={self.drivers!r} is invalid; allowed {', '.join(DRIVERS)}")
        if self.latitude is not None:
            _check_range(owner, "latitude", self.latitude, (-90.0, 90.0), " deg")
        if self.longitude is not None:
            _check_range(owner, "longitude", self.longitude, (-180.0, 180.0), " deg")

    def _check_links(self, owner: str) -> None:
        for i, link in enumerate(self.signal.links):
            approach = self._index.get(link.approach)
            if approach is None:
                raise ValueError(
                    f"{owner}: signal.links[{i}].approach={link.approach!r} is not an approach; allowed "
                    f"{', '.join(self._index)}"
                )
            if link.from_lane >= approach.lanes:
                raise ValueError(
                    f"{owner}: signal.links[{i}].from_lane={link.from_lane} is invalid; approach {link.approach} has "
                    f"{approach.lanes} lanes"
                )
        for name in self._index:
            if not self.signal.link_indices(name):
                raise ValueError(f"{owner}: approach {name} has no signal link; every approach needs at least one")

    # --- access -----------------------------------------------------------------------------------------

    @property
    def approach_names(self) -> tuple[str, ...]:
        """Names of the approaches, sorted."""
        return tuple(self._index)

    @property
    def inflow_approaches(self) -> tuple[ApproachContext, ...]:
        """The approaches that get inflow: the task's approach only, or all of them."""
        if self.task_approach is None:
            return self.approaches
        return (self._index[self.task_approach],)

    def approach(self, name: str) -> ApproachContext:
        """The approach with this name.

        :param name: ``"A"``..``"D"``
        :raises ValueError: when there is no such approach
        """
        try:
            return self._index[name]
        except KeyError:
            raise ValueError(
                f"ScenarioContext {self.name!r}: approach {name!r} does not exist; allowed {', '.join(self._index)}"
            ) from None

    def green_time(self, approach_name: str, direction: str | None = None) -> float:
        """Green time per cycle of an approach (s), see :meth:`SignalPlan.green_time`."""
        self.approach(approach_name)
        return self.signal.green_time(approach_name, direction)

    def red_time(self, approach_name: str, direction: str | None = None) -> float:
        """Red time per cycle of an approach (s), see :meth:`SignalPlan.red_time`."""
        self.approach(approach_name)
        return self.signal.red_time(approach_name, direction)

    def destinations(self, approach_name: str) -> dict[str, str]:
        """Exit approach of each movement of an approach, from the signal links.

        :param approach_name: approach name
        :return: mapping ``{"r": "D", "s": "C", "l": "B"}`` (only the movements that exist; partial turns
            ``R``/``L`` count as ``r``/``l``)
        """
        self.approach(approach_name)
        out: dict[str, str] = {}
        for link in self.signal.links:
            # SUMO marks slight turns at skewed junctions as partial ("R", "L"): they are the right/left exits
            direction = {"R": "r", "L": "l"}.get(link.direction, link.direction)
            if link.approach == approach_name and direction in ("r", "s", "l"):
                out.setdefault(direction, link.to_approach)
        return out

    def exit_shares(self, approach_name: str) -> dict[str, float]:
        """Share of an approach's traffic going to each exit, by :attr:`turn_rule`.

        ``"intersectionzoo"`` (IntersectionZoo's rule, its ``get_turns``): the exits reached by the approach's
        links (turnarounds included) are ordered by ``(letter(exit) - letter(approach)) mod n`` descending, ``n``
        the number of approaches with lanes; the dataset's letters run one way around the junction, so this is
        meant to run from the right to the left. Ties (when an exit-only leg makes two keys equal) are broken by
        the same key counted over every leg, descending, then by the letter: IntersectionZoo leaves them to the
        iteration order of a Python set, which depends on the string-hash seed. Then

        - 1 exit: all the traffic; 3 exits: right / straight / left shares of :attr:`turn_shares` in that order;
        - 2 exits: the straight share plus the larger of the other two (0.9) to the first exit when both exits
          have the same number of links or the first has more, else the right share (0.1) to the first and the
          rest to the second (IntersectionZoo's right and left shares are equal, so this rule reads them as the
          first and last of :attr:`turn_shares`);
        - 4 or more exits: in proportion to the number of links to each exit.

        ``"sumo_direction"``: the shares of :attr:`turn_shares` by SUMO's right / straight / left labels of the
        links (:meth:`destinations`); a movement without exit gives its share to the others, in proportion.

        :param approach_name: approach name
        :return: exit approach name -> share (summing to 1), in the rule's order
        """
        self.approach(approach_name)
        right, straight, left = self.turn_shares
        if self.turn_rule == "sumo_direction":
            index = {"r": 0, "s": 1, "l": 2}
            by_direction = {d: self.turn_shares[index[d]] for d in self.destinations(approach_name)}
            total = sum(by_direction.values())
            exits = self.destinations(approach_name)
            if total <= 0:  # only movements whose nominal share is 0 exist: split evenly
                return {exits[d]: 1.0 / len(exits) for d in exits}
            return {exits[d]: s / total for d, s in by_direction.items()}
        counts: dict[str, int] = {}
        for link in self.signal.links:
            if link.approach == approach_name:
                counts[link.to_approach] = counts.get(link.to_approach, 0) + 1
        legs = sorted(set(self.approach_names) | {link.to_approach for link in self.signal.links})
        letter = APPROACH_NAMES.index
        origin = letter(approach_name)
        n, n_legs = len(self.approaches), len(legs)
        order = sorted(
            counts,
            key=lambda d: (-((letter(d) - origin) % n), -((letter(d) - origin) % n_legs), d),
        )
        if len(order) == 1:
            return {order[0]: 1.0}
        if len(order) == 3:
            return dict(zip(order, (right, straight, left)))
        if len(order) == 2:
            first, second = order
            if counts[first] >= counts[second]:
                return {first: 1.0 - left, second: left}
            return {first: right, second: 1.0 - right}
        total = sum(counts.values())
        return {d: counts[d] / total for d in order}

    def replace(self, **changes: Any) -> ScenarioContext:
        """A copy with some fields changed (validated again).

        :param changes: field values, e.g. ``penetration=0.3``
        """
        return replace(self, **changes)

    # --- serialisation ----------------------------------------------------------------------------------

    def to_dict(self) -> dict[str, Any]:
        """JSON-able dict of the context (tuples become lists)."""
        out: dict[str, Any] = {}
        for f in fields(self):
            if f.name.startswith("_"):
                continue
            value = getattr(self, f.name)
            if f.name == "approaches":
                value = [asdict(a) for a in value]
            elif f.name == "vehicle_mix":
                value = [asdict(e) for e in value]
            elif f.name == "signal":
                value = {
                    "phases": [asdict(p) for p in value.phases],
                    "links": [asdict(link) for link in value.links],
                    "offset": value.offset,
                }
            elif f.name == "turn_shares":
                value = list(value)
            out[f.name] = value
        return out

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> ScenarioContext:
        """Context from :meth:`to_dict` output.

        :param data: dict as produced by :meth:`to_dict`
        :raises ValueError: on unknown or missing fields and on invalid values
        """
        if not isinstance(data, Mapping):
            raise ValueError(f"ScenarioContext.from_dict: expected a mapping, got {type(data).__name__}")
        known = {f.name for f in fields(cls) if f.init}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"ScenarioContext.from_dict: unknown fields {sorted(unknown)}; allowed {sorted(known)}")
        kwargs = dict(data)
        try:
            kwargs["approaches"] = tuple(ApproachContext(**a) for a in data["approaches"])
            signal = data["signal"]
            kwargs["signal"] = SignalPlan(
                phases=tuple(SignalPhase(**p) for p in signal["phases"]),
                links=tuple(SignalLink(**link) for link in signal["links"]),
                offset=signal.get("offset", 0.0),
            )
            if "vehicle_mix" in data:
                kwargs["vehicle_mix"] = tuple(VehicleMixEntry(**e) for e in data["vehicle_mix"])
            if "turn_shares" in data:
                kwargs["turn_shares"] = tuple(data["turn_shares"])
        except (KeyError, TypeError) as error:
            raise ValueError(f"ScenarioContext.from_dict: malformed data ({type(error).__name__}: {error})") from None
        return cls(**kwargs)

    def content_hash(self) -> str:
        """Stable hash of the whole context (16 hex digits): equal contexts give equal hashes across runs."""
        # memoised: the context is immutable (stored beside the fields, bypassing the frozen __setattr__)
        if "_content_hash" not in self.__dict__:
            self.__dict__["_content_hash"] = _hash(self.to_dict())
        return self.__dict__["_content_hash"]

    def network_key(self) -> str:
        """Hash of what shapes the road network: approach geometry and the signal plan (not the demand)."""
        if "_network_key" not in self.__dict__:
            geometry = [{k: v for k, v in asdict(a).items() if k != "demand"} for a in self.approaches]
            signal = self.to_dict()["signal"]
            self.__dict__["_network_key"] = _hash({"approaches": geometry, "signal": signal, "net_file": self.net_file})
        return self.__dict__["_network_key"]


def _hash(obj: Any) -> str:
    text = json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


# --- standard signal layouts for generated (not imported) scenarios ---------------------------------------


def turn_target(approach: str, direction: str) -> str:
    """Exit reached from an approach by a movement, with approaches clockwise A (N), B (E), C (S), D (W).

    :param approach: approach name
    :param direction: ``"r"``, ``"s"`` or ``"l"``
    :return: exit approach name
    """
    shift = {"r": 3, "s": 2, "l": 1}[direction]
    return GENERATED_APPROACH_NAMES[(GENERATED_APPROACH_NAMES.index(approach) + shift) % 4]


def standard_links(lanes: Mapping[str, int]) -> tuple[SignalLink, ...]:
    """Link layout used for generated networks (the IntersectionZoo layout).

    Per approach in name order: right turn from lane 0, straight from every lane, left from the last lane;
    movements towards a missing leg are dropped. Straight lane i goes to exit lane i; right turns go to
    exit lane 0, left turns to the exit's last lane (exits have as many lanes as the widest straight feed).

    :param lanes: lanes per present approach, e.g. ``{"A": 2, "B": 1, "C": 2}``
    :return: links in link-index order
    """
    exit_lanes = exit_lane_counts(lanes)
    links: list[SignalLink] = []
    for name in sorted(lanes):
        n = lanes[name]
        right, straight, left = (turn_target(name, d) for d in ("r", "s", "l"))
        if right in lanes:
            links.append(SignalLink(name, "r", 0, right, 0))
        if straight in lanes:
            links.extend(SignalLink(name, "s", i, straight, i) for i in range(n))
        if left in lanes:
            links.append(SignalLink(name, "l", n - 1, left, exit_lanes[left] - 1))
    return tuple(links)


def exit_lane_counts(lanes: Mapping[str, int]) -> dict[str, int]:
    """Lanes of each exit ``TL2X`` in generated networks: its own approach's lanes or the opposite's, if wider.

    :param lanes: lanes per present approach
    """
    return {name: max(n, lanes.get(turn_target(name, "s"), 0)) for name, n in lanes.items()}


def standard_signal_plan(
    approaches: Sequence[ApproachContext],
    cycle: float,
    n_green_phases: int = 2,
    offset: float = 0.0,
    yellow: float = 3.0,
    left_fraction: float = 0.25,
    min_green: float = 5.0,
) -> SignalPlan:
    """A two-group static plan for generated networks: group 1 = approaches A and C, group 2 = B and D.

    - 2 green phases: each group's right and straight green, left turns permissive (``g``);
    - 3 green phases: group 1 through, group 1 protected left, group 2 all (like IntersectionZoo's plans);
    - 4 green phases: through and protected left for each group.

    Each green phase is followed by a yellow phase. The green time is split between the groups in
    proportion to their critical flow (largest demand × lanes in the group), clipped to 25-75 %.

    :param approaches: the approaches (3 or 4)
    :param cycle: cycle length (s), including the yellow phases
    :param n_green_phases: 2, 3 or 4
    :param offset: program offset (s)
    :param yellow: duration of each yellow phase (s)
    :param left_fraction: share of a group's green given to its protected-left phase
    :param min_green: minimal green phase duration (s)
    :return: the plan
    """
    if n_green_phases not in (2, 3, 4):
        raise ValueError(f"standard_signal_plan: n_green_phases={n_green_phases!r} is invalid; allowed 2, 3, 4")
    lanes = {a.name: a.lanes for a in approaches}
    links = standard_links(lanes)
    groups = (("A", "C"), ("B", "D"))
    # a protected-left phase only where the group has left turns (a T junction may have none)
    with_left = [
        (n_green_phases == 4 or (n_green_phases == 3 and g == 0))
        and any(link.approach in group and link.direction == "l" for link in links)
        for g, group in enumerate(groups)
    ]
    n_phases = 2 + sum(with_left)
    critical = [max((a.flow for a in approaches if a.name in g), default=0.0) + 1.0 for g in groups]
    total_green = cycle - yellow * n_phases
    if total_green < min_green * n_phases:
        raise ValueError(
            f"standard_signal_plan: cycle={cycle} s is too short for {n_phases} phases; need at least "
            f"{n_phases * (min_green + yellow)} s"
        )
    # clip the split so the minor group still gets a usable green
    share = min(max(critical[0] / sum(critical), 0.25), 0.75)
    group_green = [total_green * share, total_green * (1.0 - share)]
    # plan: list of (green seconds, {link index: state})
    specs: list[tuple[float, dict[int, str]]] = []
    for g, group in enumerate(groups):
        members = [i for i, link in enumerate(links) if link.approach in group]
        if with_left[g]:
            through = {i: "G" for i in members if links[i].direction != "l"}
            left = {i: "G" for i in members if links[i].direction == "l"}
            left_green = group_green[g] * left_fraction
            specs.append((group_green[g] - left_green, through))
            specs.append((left_green, left))
        else:  # left turns permissive: minor green
            specs.append((group_green[g], {i: ("g" if links[i].direction == "l" else "G") for i in members}))
    # raise short phases to min_green, taking the time from the longest phase
    durations = [max(min_green, round(d)) for d, _ in specs]
    durations[durations.index(max(durations))] -= sum(durations) - round(total_green)
    phases: list[SignalPhase] = []
    for duration, (_, open_links) in zip(durations, specs):
        green = "".join(open_links.get(i, "r") for i in range(len(links)))
        amber = "".join("y" if i in open_links else "r" for i in range(len(links)))
        phases.append(SignalPhase(float(duration), green))
        phases.append(SignalPhase(float(yellow), amber))
    plan_cycle = sum(p.duration for p in phases)
    return SignalPlan(tuple(phases), links, float(offset) % plan_cycle)


def make_context(
    name: str,
    approaches: Iterable[ApproachContext],
    cycle: float = 60.0,
    n_green_phases: int = 2,
    offset: float = 0.0,
    **kwargs: Any,
) -> ScenarioContext:
    """Convenience: a context with the standard links and signal plan for the given approaches.

    :param name: scenario name
    :param approaches: 3 or 4 approaches
    :param cycle: cycle length (s)
    :param n_green_phases: 2, 3 or 4 (see :func:`standard_signal_plan`)
    :param offset: program offset (s)
    :param kwargs: other :class:`ScenarioContext` fields
    """
    approaches = tuple(sorted(approaches, key=lambda a: a.name))
    names = [a.name for a in approaches]
    if not (3 <= len(names) <= 4 and set(names) <= set(GENERATED_APPROACH_NAMES)):
        raise ValueError(
            f"make_context {name!r}: approaches {names} are invalid; generated intersections have 3 or 4 of "
            f"{', '.join(GENERATED_APPROACH_NAMES)}"
        )
    signal = standard_signal_plan(approaches, cycle, n_green_phases, offset)
    return ScenarioContext(name=name, approaches=approaches, signal=signal, **kwargs)
