"""NeuralMOVES: IntersectionZoo's neural surrogates of the US EPA MOVES model, the MRMEL paper's CO2 metric.

The MRMEL paper's Table 1 measures CO2 with the surrogates IntersectionZoo trained on MOVES: one small
MLP per (fuel, model year, MOVES source type), ``rate = w2 · tanh(W1 x + b1) + b2`` with
``x = (speed, acceleration, grade, temperature, humidity)``, giving a CO2 rate in g/s. This module
evaluates them in numpy, vectorised over vehicles, as an :class:`~mrmel_sb3.ecodriving.emissions.EmissionModel`
selected by name (:func:`~mrmel_sb3.ecodriving.simulation.make_emission_model`, ``env.emission_model: neuralmoves``,
``mrmel-sb3 evaluate --emission-model neuralmoves``).

This is the default emission model (of the env's reward, of evaluation, ``reproduce`` and ``quickstart``):
the benchmark's emission is NeuralMOVES with each vehicle's own MOVES type (IntersectionZoo's fleet,
:mod:`~mrmel_sb3.ecodriving.drivers`) at 68 °F / 46 %. SUMO's HBEFA4 model stays selectable (``"sumo"``);
it follows each vType's emission class (a MOVES type maps to the nearest HBEFA 4 class,
:func:`~mrmel_sb3.ecodriving.context.emission_class`) and SUMO's own lane slope.

How IntersectionZoo uses the networks (its ``code/sumo/physical_models.py``), and what we do:

- **inputs**: speed (m/s) and acceleration (m/s²) rounded to 0.1; grade rounded to a multiple of 5
  (MOVES' grade resolution). IntersectionZoo passes SUMO's vehicle slope, which is in *degrees*, so
  ``grade_unit="degree"`` (default) converts our rise/run grade to degrees first;
  ``grade_unit="percent"`` uses percent grade (MOVES' own unit) instead. With either unit the dataset's
  grades (``|grade| <= 0.11``) only reach the 0 and ±5 steps (±10 in percent);
- **weather**: temperature and humidity rounded to integers. MOVES' meteorology is in °F and
  IntersectionZoo's training condition ``"68_46"`` is 20 °C, 46 %, so our °C are converted to °F
  (IntersectionZoo's evaluation script default ``"20_50"`` passes 20 unconverted, i.e. −6.7 °C if read
  as °F; we do not reproduce that);
- **vehicle**: model year ``2019 − min(age, 10)`` (networks exist for 2009–2019); fuel ``gasoline`` →
  ``gas``, ``diesel`` → ``diesel``; the source type is the vehicle's own MOVES type when it has one
  (``EmissionInputs.source_type``: IntersectionZoo's fleet, 21 / 31 / 32 / 42), else its class maps to one
  by :data:`SOURCE_TYPES`
  (``passenger`` → 21 passenger car, ``delivery`` → 32 light commercial truck, ``truck`` → 32: no
  heavy-truck surrogate exists and IntersectionZoo itself drives type 32 as its truck, so heavy trucks
  are underestimated; ``bus`` → 42 transit bus); electric vehicles emit 0;
- **idling floor**: IntersectionZoo takes ``max(network, idling rate)`` with the idling rate from
  ``idling_consumption.csv``, a table that is in no copy available to us. We derive the floor from the
  network itself: its output at speed 0, acceleration 0, grade 0 for the same vehicle and weather,
  clipped at 0 g/s (:meth:`NeuralMOVESEmissionModel.idling_rates`). The networks fit idling poorly
  (about 0.0–0.3 g/s for 2009–2019 gasoline cars at 20 °C, negative for some buses), so a stop costs
  less than in MOVES; the final rate is never negative;
- **output**: g/s of CO2; the grams of a step are ``rate × step_length`` (IntersectionZoo multiplies by
  its 0.5 s step).

The weights (MIT licence, ``data/neuralmoves/LICENSE`` and ``SOURCE``) ship as one compressed ``.npz``
written by ``tools/convert_neuralmoves.py``; they are loaded once per process on first use, so neither
torch nor the original ``.pt`` files are needed at run time.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mrmel_sb3.ecodriving.emissions import EmissionInputs, EmissionModel

#: The packaged weights (88 networks).
WEIGHTS_FILE = Path(__file__).resolve().parent / "data" / "neuralmoves" / "neuralmoves.npz"
#: Our vehicle classes (SUMO vClass names) → MOVES source type.
SOURCE_TYPES: Mapping[str, int] = {"passenger": 21, "delivery": 32, "truck": 32, "bus": 42}
#: Our fuel names → the surrogates' fuel names (``electric`` emits nothing and has no network).
MOVES_FUELS: Mapping[str, str] = {"gasoline": "gas", "diesel": "diesel"}
#: Newest model year of the surrogates; a vehicle of age ``a`` is of year ``NEWEST_MODEL_YEAR - min(a, MAX_AGE)``.
NEWEST_MODEL_YEAR = 2019
MAX_AGE = 10
#: Input resolutions of IntersectionZoo: speed (m/s), acceleration (m/s²), grade (degrees or percent).
SPEED_RESOLUTION = 0.1
ACCEL_RESOLUTION = 0.1
GRADE_RESOLUTION = 5.0
GRADE_UNITS = ("degree", "percent")
#: With at most this many distinct networks among the vehicles of a step, one batched forward per network;
#: with more (IntersectionZoo's fleet), one forward with each vehicle's weights gathered.
GROUPED_NETWORKS = 4


@dataclass(frozen=True)
class NeuralMOVESWeights:
    """The surrogates stacked along a first axis of length ``G`` (float64 for evaluation).

    :param keys: ``(fuel, model year, source type)`` of each network, e.g. ``("gas", 2014, 21)``
    :param layer1_weight: ``(G, 32, 5)``
    :param layer1_bias: ``(G, 32)``
    :param layer2_weight: ``(G, 32)``
    :param layer2_bias: ``(G,)``
    """

    keys: tuple[tuple[str, int, int], ...]
    layer1_weight: np.ndarray
    layer1_bias: np.ndarray
    layer2_weight: np.ndarray
    layer2_bias: np.ndarray

    def index(self, fuel: str, model_year: int, source_type: int) -> int:
        """Position of one network.

        :param fuel: ``gas`` or ``diesel``
        :param model_year: 2009..2019
        :param source_type: MOVES source type (21, 31, 32, 42)
        """
        key = (fuel, int(model_year), int(source_type))
        try:
            return self._positions[key]
        except KeyError:
            raise ValueError(f"NeuralMOVES: no network for (fuel, model year, source type)={key}") from None

    @functools.cached_property
    def _positions(self) -> dict[tuple[str, int, int], int]:
        return {k: i for i, k in enumerate(self.keys)}

    def rate(self, index: int, x: np.ndarray) -> np.ndarray:
        """Raw output of network ``index`` (g/s, unfloored) for inputs ``x`` of shape ``(n, 5)``.

        :param index: network position
        :param x: already rounded inputs (speed, acceleration, grade, temperature °F, humidity %)
        """
        hidden = np.tanh(x @ self.layer1_weight[index].T + self.layer1_bias[index])
        return hidden @ self.layer2_weight[index] + self.layer2_bias[index]

    def rate_each(self, index: np.ndarray, x: np.ndarray) -> np.ndarray:
        """Raw output (g/s, unfloored) of network ``index[i]`` for input ``x[i]``, shape ``(n,)``.

        :param index: network position of each input, shape ``(n,)``
        :param x: already rounded inputs, shape ``(n, 5)``
        """
        pre = np.einsum("nij,nj->ni", self.layer1_weight[index], x) + self.layer1_bias[index]
        return np.einsum("ni,ni->n", np.tanh(pre), self.layer2_weight[index]) + self.layer2_bias[index]

    def rate_all(self, x: np.ndarray) -> np.ndarray:
        """Raw output of every network (g/s, unfloored) for one input ``x`` of shape ``(5,)``, shape ``(G,)``.

        :param x: already rounded input (speed, acceleration, grade, temperature °F, humidity %)
        """
        hidden = np.tanh(self.layer1_weight @ x + self.layer1_bias)
        return np.einsum("gi,gi->g", hidden, self.layer2_weight) + self.layer2_bias


@functools.lru_cache(maxsize=4)
def load_weights(path: str | None = None) -> NeuralMOVESWeights:
    """The surrogates of a ``.npz`` written by ``tools/convert_neuralmoves.py`` (cached per process).

    :param path: file (default: the packaged :data:`WEIGHTS_FILE`)
    """
    file = Path(path) if path is not None else WEIGHTS_FILE
    if not file.is_file():
        raise FileNotFoundError(f"NeuralMOVES weights {file} not found; reinstall mrmel-sb3 or pass weights_file")
    with np.load(file, allow_pickle=False) as data:
        keys = tuple((str(f), int(y), int(t)) for f, y, t in zip(data["fuel"], data["model_year"], data["source_type"]))
        return NeuralMOVESWeights(
            keys=keys,
            layer1_weight=data["layer1_weight"].astype(np.float64),
            layer1_bias=data["layer1_bias"].astype(np.float64),
            layer2_weight=data["layer2_weight"].astype(np.float64),
            layer2_bias=data["layer2_bias"].astype(np.float64),
        )


def model_year(age: np.ndarray | float) -> np.ndarray:
    """MOVES model year of vehicles of this age: ``2019 − min(age, 10)`` (IntersectionZoo's mapping).

    :param age: vehicle age (years)
    """
    years = np.clip(np.asarray(age, dtype=np.float64), 0, MAX_AGE).astype(np.int64)
    return NEWEST_MODEL_YEAR - years


def moves_inputs(
    speed: np.ndarray,
    acceleration: np.ndarray,
    grade: np.ndarray,
    temperature: np.ndarray,
    humidity: np.ndarray,
    grade_unit: str = "degree",
) -> np.ndarray:
    """The surrogates' rounded inputs, shape ``(n, 5)``.

    :param speed: m/s (rounded to 0.1)
    :param acceleration: m/s² (rounded to 0.1)
    :param grade: rise / run (converted to ``grade_unit``, rounded to a multiple of 5)
    :param temperature: °C (converted to °F, rounded to an integer)
    :param humidity: relative humidity % (rounded to an integer)
    :param grade_unit: ``degree`` (IntersectionZoo) or ``percent`` (MOVES)
    """
    if grade_unit not in GRADE_UNITS:
        raise ValueError(f"NeuralMOVES: grade_unit={grade_unit!r} is invalid; allowed: {list(GRADE_UNITS)}")
    grade = np.asarray(grade, dtype=np.float64)
    scaled = np.degrees(np.arctan(grade)) if grade_unit == "degree" else 100.0 * grade
    # as Python's round() in IntersectionZoo, up to float ties (halves to even; rint(10x)/10 vs decimal)
    return np.stack(
        [
            np.round(np.asarray(speed, dtype=np.float64), 1),
            np.round(np.asarray(acceleration, dtype=np.float64), 1),
            np.round(scaled / GRADE_RESOLUTION) * GRADE_RESOLUTION,
            np.round(np.asarray(temperature, dtype=np.float64) * 1.8 + 32.0),
            np.round(np.asarray(humidity, dtype=np.float64)),
        ],
        axis=1,
    )


def _codes(values: np.ndarray, table: Mapping[str, int], what: str) -> np.ndarray:
    """``table[value]`` of every entry (a dict look-up each, in C through ``map``)."""
    try:
        return np.fromiter(map(table.__getitem__, values), dtype=np.int64, count=len(values))
    except KeyError as err:
        raise ValueError(f"NeuralMOVES: {what}={str(err.args[0])!r} is invalid; allowed: {sorted(table)}") from None


class NeuralMOVESEmissionModel(EmissionModel):
    """IntersectionZoo's NeuralMOVES CO2 surrogates (the MRMEL paper's metric), vectorised over vehicles.

    Per step, vehicles are grouped by network (fuel, model year, source type): one batched matrix product per
    network when there are a few, one product with each vehicle's weights gathered when there are many
    (IntersectionZoo's fleet); see the module docstring for the input conventions and the idling floor.

    :param grade_unit: unit the grade is given to the networks in: ``degree`` (IntersectionZoo's use,
        default) or ``percent`` (MOVES' unit)
    :param idling_floor: floor each rate at the network's own idling rate (IntersectionZoo floors at its
        idling table); with ``False`` rates are only clipped at 0
    :param source_types: override of :data:`SOURCE_TYPES` (vehicle class → MOVES source type)
    :param weights_file: a ``.npz`` of surrogates (default: the packaged one)
    """

    name = "neuralmoves"
    uses_sumo_co2 = False

    def __init__(
        self,
        grade_unit: str = "degree",
        idling_floor: bool = True,
        source_types: Mapping[str, int] | None = None,
        weights_file: str | Path | None = None,
    ) -> None:
        if grade_unit not in GRADE_UNITS:
            raise ValueError(
                f"NeuralMOVESEmissionModel: grade_unit={grade_unit!r} is invalid; allowed: {list(GRADE_UNITS)}"
            )
        self.grade_unit = grade_unit
        self.idling_floor = bool(idling_floor)
        self.source_types = dict(SOURCE_TYPES if source_types is None else source_types)
        self.weights_file = None if weights_file is None else str(weights_file)
        self._weights: NeuralMOVESWeights | None = None
        self._table: np.ndarray | None = None
        self._floors: dict[tuple[float, float], np.ndarray] = {}

    @property
    def weights(self) -> NeuralMOVESWeights:
        """The surrogates (loaded on first use)."""
        if self._weights is None:
            self._weights = load_weights(self.weights_file)
        return self._weights

    def _network_table(self) -> np.ndarray:
        # (fuel, year - 2009, source type) -> network position, -1 where none exists
        if self._table is None:
            w = self.weights
            self._fuels = sorted({k[0] for k in w.keys})
            self._years = (min(k[1] for k in w.keys), max(k[1] for k in w.keys))
            self._types = sorted({k[2] for k in w.keys})
            table = np.full((len(self._fuels), self._years[1] - self._years[0] + 1, len(self._types)), -1, np.int64)
            for i, (fuel, year, st) in enumerate(w.keys):
                table[self._fuels.index(fuel), year - self._years[0], self._types.index(st)] = i
            self._fuel_codes = {name: self._fuels.index(moves) for name, moves in MOVES_FUELS.items()}
            self._fuel_codes["electric"] = -1
            missing = sorted(set(self.source_types.values()) - set(self._types))
            if missing:
                raise ValueError(
                    f"NeuralMOVESEmissionModel: source_types {missing} have no network; allowed: {self._types}"
                )
            self._type_codes = {name: self._types.index(st) for name, st in self.source_types.items()}
            self._table = table
        return self._table

    def network_index(
        self,
        vehicle_class: np.ndarray,
        fuel: np.ndarray,
        age: np.ndarray,
        source_type: np.ndarray | None = None,
    ) -> np.ndarray:
        """Network position of each vehicle, ``-1`` for electric ones.

        :param vehicle_class: our vehicle classes (``passenger``, ``delivery``, ``truck``, ``bus``)
        :param fuel: ``gasoline``, ``diesel`` or ``electric``
        :param age: vehicle age (years)
        :param source_type: each vehicle's own MOVES source type (IntersectionZoo's fleet); 0 or ``None``: by
            its vehicle class (:attr:`source_types`)
        """
        table = self._network_table()
        fuel_code = _codes(fuel, self._fuel_codes, "fuel")
        type_code = _codes(vehicle_class, self._type_codes, "vehicle_class")
        if source_type is not None:
            own = np.asarray(source_type, dtype=np.int64)
            known = own > 0
            if known.any():
                lookup = np.full(max(self._types) + 1, -1, dtype=np.int64)
                lookup[self._types] = np.arange(len(self._types))
                wanted = own[known]
                codes = np.where(wanted < len(lookup), lookup[np.minimum(wanted, len(lookup) - 1)], -1)
                if (codes < 0).any():
                    bad = sorted(set(wanted[codes < 0].tolist()))
                    raise ValueError(f"NeuralMOVES: source_type {bad} has no network; allowed: {self._types}")
                type_code = type_code.copy()
                type_code[known] = codes
        year_code = np.clip(model_year(age) - self._years[0], 0, table.shape[1] - 1)
        index = table[np.maximum(fuel_code, 0), year_code, type_code]
        return np.where(fuel_code < 0, -1, index)

    def idling_rates(self, temperature_f: float, humidity: float) -> np.ndarray:
        """The floor of every network (g/s): its own output at speed 0, acceleration 0, grade 0, clipped at 0.

        One extra entry at the end (0) serves index ``-1`` (electric vehicles). Cached per condition.

        :param temperature_f: rounded temperature (°F)
        :param humidity: rounded relative humidity (%)
        """
        key = (float(temperature_f), float(humidity))
        floors = self._floors.get(key)
        if floors is None:
            raw = self.weights.rate_all(np.array([0.0, 0.0, 0.0, key[0], key[1]]))
            floors = self._floors[key] = np.append(np.maximum(raw, 0.0), 0.0)
        return floors

    def rate(self, inputs: EmissionInputs) -> np.ndarray:
        """CO2 rate of each vehicle (g/s), 0 for electric vehicles.

        :param inputs: the vehicles' state
        """
        n = len(inputs.speed)
        rates = np.zeros(n)
        if n == 0:
            return rates
        index = self.network_index(inputs.vehicle_class, inputs.fuel, inputs.age, inputs.source_type)
        index[np.asarray(inputs.electric, dtype=bool)] = -1
        x = moves_inputs(inputs.speed, inputs.acceleration, inputs.grade, inputs.temperature, inputs.humidity,
                         self.grade_unit)  # fmt: skip
        weights = self.weights
        order = np.argsort(index, kind="stable")
        sorted_index = index[order]
        bounds = np.flatnonzero(sorted_index[1:] != sorted_index[:-1]) + 1
        if len(bounds) + 1 <= GROUPED_NETWORKS:
            for rows in np.split(order, bounds):  # one batch per network: one or a few (a single-type fleet)
                net = int(index[rows[0]])
                if net >= 0:  # electric vehicles (-1) keep 0 tailpipe CO2
                    rates[rows] = weights.rate(net, x[rows])
        else:
            # IntersectionZoo's fleet: 20-40 networks among 50-400 vehicles; one forward with each vehicle's own
            # weights gathered (measured 0.6-3.9 ms a step for 50-400 vehicles, 4-8x faster than a batch each)
            own = np.flatnonzero(index >= 0)
            rates[own] = weights.rate_each(index[own], x[own])
        if self.idling_floor:
            rates = np.maximum(rates, self._floors_of(index, x))
        return np.maximum(rates, 0.0)

    def _floors_of(self, index: np.ndarray, x: np.ndarray) -> np.ndarray:
        # weather is scenario-wide: usually one condition for all vehicles, so one cached table
        temp, hum = x[:, 3], x[:, 4]
        if (temp == temp[0]).all() and (hum == hum[0]).all():
            return self.idling_rates(temp[0], hum[0])[index]
        cond, inverse = np.unique(x[:, 3:5], axis=0, return_inverse=True)
        tables = np.stack([self.idling_rates(t, h) for t, h in cond])
        return tables[inverse.reshape(-1), index]

    def __call__(self, inputs: EmissionInputs) -> np.ndarray:
        return self.rate(inputs) * float(inputs.step_length)

    def __getstate__(self) -> dict[str, Any]:
        # worker processes reload the (cached) weights instead of receiving them through a pipe
        state = self.__dict__.copy()
        state.update(_weights=None, _table=None, _floors={})
        return state

    def __repr__(self) -> str:
        return f"NeuralMOVESEmissionModel(grade_unit={self.grade_unit!r}, idling_floor={self.idling_floor})"
