"""Sets of scenario contexts: sampled from a city profile, imported from IntersectionZoo, saved as JSON.

Profiles (:data:`PROFILES`):

- ``salt-lake-city``: calibrated to the published IntersectionZoo Salt Lake City statistics (282
  intersections): lane length 50-700 m (median 309, p10 159, p90 538), speed limits with the city's
  frequencies (6.7-31.3 m/s, median 13.4), lanes 1-4 (median 2, p90 4), grade -0.105..0.112 (median 0,
  p10 -0.024, p90 0.022), AADT per lane median 6110 (p10 1755, p90 16163) × peak factor 0.084 capped at
  900 veh/h/lane, cycle 36-123 s (median 77 s), 4, 6 or 8 phases.
- ``atlanta`` and ``dallas``: **synthetic approximations**. We do not have these cities' statistics; the
  profiles shift the Salt Lake City shape by plausible traits (Atlanta: hillier, longer cycles, more
  demand; Dallas: flat, wider and faster arterials, longer approaches). Use them for diversity, not as
  calibrated replicas.

Weather, fleet mix, electric share and the phase-count mix are our own plausible ranges, not dataset
statistics.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, overload

import numpy as np

from mrmel_sb3.ecodriving.context import (
    DEMAND_CAP,
    GENERATED_APPROACH_NAMES,
    LENGTH_RANGE,
    PEAK_FACTOR,
    ApproachContext,
    ScenarioContext,
    VehicleMixEntry,
    make_context,
)
from mrmel_sb3.ecodriving.intersectionzoo import load_intersectionzoo

FILE_FORMAT = "mrmel-sb3-scenarios"
FILE_VERSION = 1
#: Train / validation / test shares of :meth:`ScenarioSet.split_by_intersection` and its fixed seed.
SPLIT_FRACTIONS = (0.7, 0.15, 0.15)
SPLIT_SEED = 2026

_MPH = 0.44704
Knots = tuple[tuple[float, float], ...]


def _quantile(knots: Knots, u: float) -> float:
    # piecewise-linear inverse CDF through (probability, value) knots: reproduces the given quantiles exactly
    probs, values = zip(*knots)
    return float(np.interp(u, probs, values))


@dataclass(frozen=True)
class ScenarioProfile:
    """Distribution of scenario contexts for one city.

    Continuous features are drawn from piecewise-linear inverse CDFs through ``(probability, value)``
    knots, so the stated quantiles hold by construction.

    :param name: profile name
    :param description: one line on what it is calibrated to (or that it is synthetic)
    :param length_knots: approach length (m)
    :param speed_weights: ``(speed limit m/s, weight)`` pairs
    :param lane_weights: probability of 1, 2, 3, 4 lanes
    :param grade_knots: grade (rise/run)
    :param aadt_knots: AADT per lane
    :param cycle_knots: cycle length (s)
    :param green_phase_weights: ``(number of green phases, weight)``: 2, 3, 4 green phases = 4, 6, 8 phases
    :param three_leg_share: probability of a T junction (one approach missing)
    :param temperature_range: uniform range (degC)
    :param humidity_range: uniform range (%)
    :param penetration_range: uniform range of the AV penetration when not fixed
    :param electric_share_range: uniform range of the electric share
    :param fleet: base vehicle mix
    :param age_shift_range: integer range added to every fleet age (a newer or older fleet per scenario)
    :param peak_factor: AADT -> veh/h
    :param demand_cap: cap of the demand (veh/h/lane)
    """

    name: str
    description: str
    length_knots: Knots
    speed_weights: tuple[tuple[float, float], ...]
    lane_weights: tuple[float, float, float, float]
    grade_knots: Knots
    aadt_knots: Knots
    cycle_knots: Knots
    green_phase_weights: tuple[tuple[int, float], ...]
    three_leg_share: float
    temperature_range: tuple[float, float]
    humidity_range: tuple[float, float]
    penetration_range: tuple[float, float] = (0.1, 1.0)
    electric_share_range: tuple[float, float] = (0.0, 0.1)
    fleet: tuple[VehicleMixEntry, ...] = (VehicleMixEntry(),)
    age_shift_range: tuple[int, int] = (-3, 3)
    peak_factor: float = PEAK_FACTOR
    demand_cap: float = DEMAND_CAP

    def sample(
        self,
        rng: np.random.Generator,
        name: str,
        penetration: float | None = None,
        length_scale: float = 1.0,
        demand_scale: float = 1.0,
    ) -> ScenarioContext:
        """Draw one scenario context.

        :param rng: random generator (the only source of randomness)
        :param name: scenario name
        :param penetration: fixed AV penetration, or ``None`` to draw it from ``penetration_range``
        :param length_scale: multiply approach lengths (shorter scenarios for fast tests; floor 20 m)
        :param demand_scale: multiply the demand after the cap
        :return: the context
        """
        names = list(GENERATED_APPROACH_NAMES)
        if rng.random() < self.three_leg_share:
            names.remove(GENERATED_APPROACH_NAMES[int(rng.integers(4))])
        speeds, speed_w = zip(*self.speed_weights)
        speed_p = np.asarray(speed_w) / sum(speed_w)
        lane_p = np.asarray(self.lane_weights) / sum(self.lane_weights)
        approaches = []
        for approach in names:
            length = _quantile(self.length_knots, rng.random()) * length_scale
            demand = min(_quantile(self.aadt_knots, rng.random()) * self.peak_factor, self.demand_cap) * demand_scale
            approaches.append(
                ApproachContext(
                    name=approach,
                    lanes=int(rng.choice(4, p=lane_p)) + 1,
                    length=round(max(length, LENGTH_RANGE[0]), 1),
                    speed_limit=round(float(speeds[rng.choice(len(speeds), p=speed_p)]), 4),
                    grade=round(_quantile(self.grade_knots, rng.random()), 4),
                    demand=round(demand, 1),
                )
            )
        cycle = round(_quantile(self.cycle_knots, rng.random()))
        phases, phase_w = zip(*self.green_phase_weights)
        n_green = int(phases[rng.choice(len(phases), p=np.asarray(phase_w) / sum(phase_w))])
        offset = float(rng.integers(cycle))
        if penetration is None:
            penetration = round(float(rng.uniform(*self.penetration_range)), 3)
        shift = int(rng.integers(self.age_shift_range[0], self.age_shift_range[1] + 1))
        fleet = _merge_mix(
            VehicleMixEntry(e.vehicle_class, e.fuel, int(np.clip(e.age + shift, 0, 40)), e.share) for e in self.fleet
        )
        return make_context(
            name,
            approaches,
            cycle=float(cycle),
            n_green_phases=n_green,
            offset=offset,
            penetration=penetration,
            temperature=round(float(rng.uniform(*self.temperature_range)), 1),
            humidity=round(float(rng.uniform(*self.humidity_range)), 1),
            vehicle_mix=fleet,
            electric_share=round(float(rng.uniform(*self.electric_share_range)), 3),
            city=self.name,
        )


def _merge_mix(entries: Iterable[VehicleMixEntry]) -> tuple[VehicleMixEntry, ...]:
    # clipping ages may make two entries equal: merge their shares
    merged: dict[tuple[str, str, int], float] = {}
    for e in entries:
        key = (e.vehicle_class, e.fuel, e.age)
        merged[key] = merged.get(key, 0.0) + e.share
    return tuple(VehicleMixEntry(c, f, a, s) for (c, f, a), s in merged.items())


def _mph(*pairs: tuple[float, float]) -> tuple[tuple[float, float], ...]:
    return tuple((mph * _MPH, w) for mph, w in pairs)


_US_FLEET = (
    VehicleMixEntry("passenger", "gasoline", 5, 0.45),
    VehicleMixEntry("passenger", "gasoline", 13, 0.30),
    VehicleMixEntry("passenger", "diesel", 8, 0.05),
    VehicleMixEntry("delivery", "gasoline", 8, 0.12),
    VehicleMixEntry("truck", "diesel", 10, 0.05),
    VehicleMixEntry("bus", "diesel", 10, 0.03),
)

#: Available profiles by name.
PROFILES: dict[str, ScenarioProfile] = {
    "salt-lake-city": ScenarioProfile(
        name="salt-lake-city",
        description="calibrated to IntersectionZoo's published Salt Lake City statistics (282 intersections)",
        length_knots=((0.0, 50.0), (0.1, 159.0), (0.5, 309.0), (0.9, 538.0), (1.0, 700.0)),
        # speed-limit frequencies of the city's 1092 approaches (15..70 mph)
        speed_weights=_mph(
            (15, 6), (20, 79), (25, 242), (30, 402), (35, 150), (40, 159), (45, 20), (50, 14), (55, 8), (70, 12)
        ),
        lane_weights=(0.28, 0.36, 0.25, 0.11),  # median 2, p90 4
        grade_knots=((0.0, -0.105), (0.1, -0.024), (0.5, 0.0), (0.9, 0.022), (1.0, 0.112)),
        aadt_knots=((0.0, 100.0), (0.1, 1755.0), (0.5, 6110.0), (0.9, 16163.0), (1.0, 40000.0)),
        cycle_knots=((0.0, 36.0), (0.5, 77.0), (1.0, 123.0)),
        green_phase_weights=((2, 0.4), (3, 0.4), (4, 0.2)),
        three_leg_share=0.15,  # about 44 of 282 intersections have an approach without lanes
        temperature_range=(-5.0, 35.0),
        humidity_range=(15.0, 80.0),
        fleet=_US_FLEET,
    ),
    "atlanta": ScenarioProfile(
        name="atlanta",
        description="SYNTHETIC approximation (no published statistics here): hillier, more demand, longer cycles",
        length_knots=((0.0, 60.0), (0.1, 180.0), (0.5, 340.0), (0.9, 600.0), (1.0, 700.0)),
        speed_weights=_mph((20, 30), (25, 150), (30, 250), (35, 250), (40, 150), (45, 80), (50, 20), (55, 10)),
        lane_weights=(0.2, 0.4, 0.28, 0.12),
        grade_knots=((0.0, -0.12), (0.1, -0.04), (0.5, 0.0), (0.9, 0.04), (1.0, 0.12)),
        aadt_knots=((0.0, 150.0), (0.1, 2200.0), (0.5, 7500.0), (0.9, 19000.0), (1.0, 45000.0)),
        cycle_knots=((0.0, 45.0), (0.5, 90.0), (1.0, 140.0)),
        green_phase_weights=((2, 0.3), (3, 0.4), (4, 0.3)),
        three_leg_share=0.2,
        temperature_range=(0.0, 35.0),
        humidity_range=(35.0, 95.0),
        fleet=_US_FLEET,
    ),
    "dallas": ScenarioProfile(
        name="dallas",
        description="SYNTHETIC approximation (no published statistics here): flat, wide and fast arterials",
        length_knots=((0.0, 60.0), (0.1, 200.0), (0.5, 380.0), (0.9, 650.0), (1.0, 700.0)),
        speed_weights=_mph((25, 80), (30, 200), (35, 250), (40, 250), (45, 150), (50, 40), (55, 20)),
        lane_weights=(0.12, 0.38, 0.35, 0.15),
        grade_knots=((0.0, -0.04), (0.1, -0.01), (0.5, 0.0), (0.9, 0.01), (1.0, 0.04)),
        aadt_knots=((0.0, 200.0), (0.1, 2500.0), (0.5, 8000.0), (0.9, 20000.0), (1.0, 50000.0)),
        cycle_knots=((0.0, 50.0), (0.5, 100.0), (1.0, 150.0)),
        green_phase_weights=((2, 0.3), (3, 0.3), (4, 0.4)),
        three_leg_share=0.12,
        temperature_range=(0.0, 40.0),
        humidity_range=(30.0, 90.0),
        fleet=(
            VehicleMixEntry("passenger", "gasoline", 5, 0.40),
            VehicleMixEntry("passenger", "gasoline", 13, 0.25),
            VehicleMixEntry("passenger", "diesel", 8, 0.04),
            VehicleMixEntry("delivery", "gasoline", 8, 0.18),
            VehicleMixEntry("truck", "diesel", 10, 0.10),
            VehicleMixEntry("bus", "diesel", 10, 0.03),
        ),
    ),
}


class ScenarioSet(Sequence[ScenarioContext]):
    """An ordered, immutable collection of scenario contexts.

    :param contexts: the contexts
    :param name: name of the set (free text)
    """

    def __init__(self, contexts: Iterable[ScenarioContext], name: str = "") -> None:
        self._contexts = tuple(contexts)
        for i, c in enumerate(self._contexts):
            if not isinstance(c, ScenarioContext):
                raise ValueError(f"ScenarioSet: contexts[{i}] is a {type(c).__name__}; expected ScenarioContext")
        self.name = name

    # --- construction -----------------------------------------------------------------------------------

    @classmethod
    def from_profile(
        cls,
        name: str,
        n: int,
        seed: int = 0,
        *,
        penetration: float | None = None,
        length_scale: float = 1.0,
        demand_scale: float = 1.0,
    ) -> ScenarioSet:
        """Sample ``n`` contexts from a city profile, deterministically from ``seed``.

        Scenario ``i`` only depends on ``(seed, i)``: the first scenarios of a larger set are the same.

        :param name: profile name, one of :data:`PROFILES`
        :param n: number of scenarios (>= 1)
        :param seed: random seed (>= 0)
        :param penetration: fixed AV penetration for all, or ``None`` to draw it per scenario
        :param length_scale: multiply approach lengths, e.g. 0.3 for fast tests
        :param demand_scale: multiply the demand
        """
        if name not in PROFILES:
            raise ValueError(f"ScenarioSet.from_profile: profile={name!r} is unknown; allowed {', '.join(PROFILES)}")
        if not isinstance(n, int) or n < 1:
            raise ValueError(f"ScenarioSet.from_profile: n={n!r} is invalid; must be an integer >= 1")
        if not isinstance(seed, int) or seed < 0:
            raise ValueError(f"ScenarioSet.from_profile: seed={seed!r} is invalid; must be an integer >= 0")
        for key, value in (("length_scale", length_scale), ("demand_scale", demand_scale)):
            if not isinstance(value, int | float) or not 0 < value <= 10 or math.isnan(value):
                raise ValueError(f"ScenarioSet.from_profile: {key}={value!r} is invalid; must be in (0, 10]")
        profile = PROFILES[name]
        contexts = [
            profile.sample(
                np.random.default_rng([seed, i]),
                f"{name}/{seed}-{i}",
                penetration=penetration,
                length_scale=length_scale,
                demand_scale=demand_scale,
            )
            for i in range(n)
        ]
        return cls(contexts, name=f"{name} (n={n}, seed={seed})")

    @classmethod
    def from_intersectionzoo(cls, path: str | os.PathLike[str], penetration: float = 0.0, **kwargs: Any) -> ScenarioSet:
        """Import IntersectionZoo tasks: a built-in dataset by name, a city folder or one intersection folder.

        ``ScenarioSet.from_intersectionzoo("salt-lake-city")`` gives the 282 real Salt Lake City intersections
        shipped with the package, one task per approach (IntersectionZoo's tasks). See
        :func:`mrmel_sb3.ecodriving.intersectionzoo.load_intersectionzoo` for the options (``tasks``, ...).

        :param path: ``"salt-lake-city"``, a city folder (subfolders with ``net.net.xml`` + ``inflows.txt``) or
            one intersection folder
        :param penetration: AV penetration rate of every imported scenario
        :param kwargs: further options of ``load_intersectionzoo``
        """
        contexts = load_intersectionzoo(path, penetration=penetration, **kwargs)
        return cls(contexts, name=f"intersectionzoo:{Path(str(path)).name}")

    # --- sequence protocol ------------------------------------------------------------------------------

    def __len__(self) -> int:
        return len(self._contexts)

    @overload
    def __getitem__(self, index: int) -> ScenarioContext: ...

    @overload
    def __getitem__(self, index: slice) -> ScenarioSet: ...

    def __getitem__(self, index: int | slice) -> ScenarioContext | ScenarioSet:
        if isinstance(index, slice):
            return ScenarioSet(self._contexts[index], name=self.name)
        return self._contexts[index]

    def __iter__(self) -> Iterator[ScenarioContext]:
        return iter(self._contexts)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, ScenarioSet) and self._contexts == other._contexts

    def __hash__(self) -> int:
        return hash(self._contexts)

    def __repr__(self) -> str:
        return f"ScenarioSet(name={self.name!r}, n={len(self)})"

    # --- operations -------------------------------------------------------------------------------------

    def sample(self, rng: np.random.Generator) -> ScenarioContext:
        """One context drawn uniformly.

        :param rng: random generator
        """
        if not self._contexts:
            raise ValueError("ScenarioSet.sample: the set is empty")
        return self._contexts[int(rng.integers(len(self._contexts)))]

    def map(self, fn: Callable[[ScenarioContext], ScenarioContext]) -> ScenarioSet:
        """A new set with ``fn`` applied to every context.

        :param fn: context -> context
        """
        return ScenarioSet((fn(c) for c in self._contexts), name=self.name)

    def with_penetration(self, penetration: float) -> ScenarioSet:
        """The same scenarios at another AV penetration (e.g. 0 for the all-human baseline).

        :param penetration: AV penetration rate in [0, 1]
        """
        return self.map(lambda c: c.replace(penetration=penetration))

    def train_test_split(self, test_fraction: float = 0.2, seed: int = 0) -> tuple[ScenarioSet, ScenarioSet]:
        """Split by scenario into disjoint train and test sets.

        Contexts that share a road network and signal plan (:meth:`ScenarioContext.network_key`: the same
        intersection, e.g. at several penetrations) always land on the same side.

        :param test_fraction: fraction of the intersections in the test set, in (0, 1)
        :param seed: shuffling seed
        :return: ``(train, test)``, each keeping the original order
        """
        if not isinstance(test_fraction, int | float) or not 0 < test_fraction < 1:
            raise ValueError(f"train_test_split: test_fraction={test_fraction!r} is invalid; must be in (0, 1)")
        keys = list(dict.fromkeys(c.network_key() for c in self._contexts))
        if len(keys) < 2:
            raise ValueError(f"train_test_split: the set has {len(keys)} distinct scenario(s); need at least 2")
        order = np.random.default_rng(seed).permutation(len(keys))
        n_test = min(max(1, round(test_fraction * len(keys))), len(keys) - 1)
        test_keys = {keys[i] for i in order[:n_test]}
        train = [c for c in self._contexts if c.network_key() not in test_keys]
        test = [c for c in self._contexts if c.network_key() in test_keys]
        return ScenarioSet(train, name=f"{self.name} [train]"), ScenarioSet(test, name=f"{self.name} [test]")

    def split_by_intersection(
        self, fractions: tuple[float, float, float] = SPLIT_FRACTIONS, seed: int = SPLIT_SEED
    ) -> dict[str, ScenarioSet]:
        """Train, validation and test sets, split by intersection (all tasks of one intersection together).

        The protocol of the experiments: choose settings on ``"validation"``, report ``"test"``. With the
        defaults the Salt Lake City dataset splits into 197 / 42 / 43 intersections.

        :param fractions: shares of the intersections in (train, validation, test), summing to 1
        :param seed: shuffling seed (the documented default :data:`SPLIT_SEED`)
        :return: ``{"train": ..., "validation": ..., "test": ...}``, each keeping the original order
        """
        if len(fractions) != 3 or any(f < 0 for f in fractions) or abs(sum(fractions) - 1) > 1e-6:
            raise ValueError(f"split_by_intersection: fractions={fractions!r} is invalid; need 3 shares summing to 1")
        keys = list(dict.fromkeys(c.network_key() for c in self._contexts))
        if len(keys) < 3:
            raise ValueError(f"split_by_intersection: the set has {len(keys)} intersection(s); need at least 3")
        order = np.random.default_rng(seed).permutation(len(keys))
        n_val = max(1, round(fractions[1] * len(keys)))
        n_test = max(1, round(fractions[2] * len(keys)))
        part = {keys[i]: "test" for i in order[:n_test]}
        part.update({keys[i]: "validation" for i in order[n_test : n_test + n_val]})
        out = {}
        for name in ("train", "validation", "test"):
            chosen = [c for c in self._contexts if part.get(c.network_key(), "train") == name]
            out[name] = ScenarioSet(chosen, name=f"{self.name} [{name}]")
        return out

    def subsample(self, n: int, seed: int = 0) -> ScenarioSet:
        """``n`` contexts drawn without replacement (all of them when ``n >= len(self)``), in original order.

        :param n: number of contexts
        :param seed: drawing seed
        """
        if n >= len(self._contexts):
            return self
        pick = np.sort(np.random.default_rng(seed).choice(len(self._contexts), size=n, replace=False))
        return ScenarioSet([self._contexts[int(i)] for i in pick], name=self.name)

    # --- files ------------------------------------------------------------------------------------------

    def to_dict(self) -> dict[str, Any]:
        """JSON-able dict of the set."""
        return {
            "format": FILE_FORMAT,
            "version": FILE_VERSION,
            "name": self.name,
            "contexts": [c.to_dict() for c in self._contexts],
        }

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write the set as JSON.

        :param path: file path (``.json``)
        :return: the path
        """
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        tmp.write_text(json.dumps(self.to_dict(), indent=1), encoding="utf-8")
        os.replace(tmp, path)
        return path

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> ScenarioSet:
        """Read a set written by :meth:`save`.

        :param path: file path
        :raises ValueError: when the file is missing or not a scenario set
        """
        path = Path(path)
        if not path.is_file():
            raise ValueError(f"ScenarioSet.load: file {path} does not exist")
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
        except json.JSONDecodeError as error:
            raise ValueError(
                f"ScenarioSet.load: file {path} is not valid JSON ({error.msg} at line {error.lineno})"
            ) from None
        if not isinstance(data, dict) or data.get("format") != FILE_FORMAT:
            raise ValueError(f"ScenarioSet.load: file {path} is not a scenario set (format must be {FILE_FORMAT!r})")
        if data.get("version") != FILE_VERSION:
            raise ValueError(
                f"ScenarioSet.load: file {path} has version={data.get('version')!r}; allowed {FILE_VERSION}"
            )
        contexts = []
        for i, item in enumerate(data.get("contexts", [])):
            try:
                contexts.append(ScenarioContext.from_dict(item))
            except ValueError as error:
                raise ValueError(f"ScenarioSet.load: file {path}, contexts[{i}]: {error}") from None
        return cls(contexts, name=data.get("name", ""))
