"""IntersectionZoo's human drivers and fleet, shipped as package data (MIT, ``data/intersectionzoo/LICENSE``).

``data/intersectionzoo`` holds, unchanged, three tables of calibrated IDM parameters (``idm_params/car.csv``,
``tru.csv``, ``bus.csv``: 2,000 rows each, columns ``mu_0`` .. ``mu_4``; ``mu_0`` is a desired speed that
IntersectionZoo drops, ``mu_1`` .. ``mu_4`` are minGap (m), tau (s), accel (m/s²) and decel (m/s²)) and its
fleet ``vehicle_mix.csv`` (248 entries ``{MOVES source type}.{fuel}.{age}`` with a probability); ``SOURCE``
names the upstream commit.

How IntersectionZoo uses them, and so do we with ``drivers="intersectionzoo"``:

- every trip draws its MOVES type, fuel and age from the fleet; the MOVES type sets the NeuralMOVES surrogate
  (and here the nearest HBEFA 4 class, :func:`~mrmel_sb3.ecodriving.context.emission_class`);
- a human trip gets its own vType: IDM, speedFactor 1 (SUMO's default speedDev 0.1 then spreads the desired
  speed), minGap / tau / accel / decel from one random row of the table of its MOVES type
  (:data:`IDM_TABLE`), length by MOVES type (:data:`LENGTHS`);
- an AV gets IntersectionZoo's ``RL_VEHICLE`` vType (:data:`AV_VTYPE`) whatever its MOVES type; its emissions
  still follow its MOVES type.
"""

from __future__ import annotations

import csv
import functools
from pathlib import Path

import numpy as np

from mrmel_sb3.ecodriving.context import MOVES_VEHICLE_CLASS, VehicleMixEntry

#: Folder of IntersectionZoo's tables in the package.
DATA_DIR = Path(__file__).resolve().parent / "data" / "intersectionzoo"
#: IDM table of each MOVES source type (a passenger truck drives like a car).
IDM_TABLE: dict[int, str] = {21: "car", 31: "car", 32: "tru", 42: "bus"}
#: Vehicle length by MOVES source type (m), SUMO's defaults as IntersectionZoo sets them.
LENGTHS: dict[int, float] = {21: 5.0, 31: 6.0, 32: 7.1, 42: 12.0}
#: IntersectionZoo's AV vType ``RL_VEHICLE``: IDM, speedFactor 1, SUMO's default speedDev.
AV_VTYPE: dict[str, float] = {"accel": 2.6, "decel": 4.5, "tau": 1.0, "min_gap": 2.0, "length": 5.0}
#: Columns of an IDM table, in the order of :func:`idm_table`.
IDM_COLUMNS = ("min_gap", "tau", "accel", "decel")
_FUELS = {"gas": "gasoline", "diesel": "diesel"}


@functools.cache
def idm_table(name: str) -> np.ndarray:
    """One of IntersectionZoo's calibrated IDM tables, shape ``(rows, 4)``: minGap, tau, accel, decel.

    :param name: ``car``, ``tru`` or ``bus``
    """
    if name not in set(IDM_TABLE.values()):
        raise ValueError(f"idm_table: name={name!r} is invalid; allowed {sorted(set(IDM_TABLE.values()))}")
    with (DATA_DIR / "idm_params" / f"{name}.csv").open(newline="", encoding="utf-8") as f:
        rows = [[float(r[f"mu_{i}"]) for i in (1, 2, 3, 4)] for r in csv.DictReader(f)]
    table = np.array(rows, dtype=np.float64)
    table.setflags(write=False)
    return table


@functools.lru_cache(maxsize=1)
def intersectionzoo_vehicle_mix() -> tuple[VehicleMixEntry, ...]:
    """IntersectionZoo's fleet as vehicle-mix entries with their MOVES type (probabilities normalised to 1)."""
    entries: list[tuple[int, str, int, float]] = []
    with (DATA_DIR / "vehicle_mix.csv").open(newline="", encoding="utf-8") as f:
        for row in csv.DictReader(f):
            moves_type, fuel, age = row["name"].split(".")
            entries.append((int(moves_type), _FUELS[fuel], int(age), float(row["probability"])))
    total = sum(e[3] for e in entries)
    return tuple(
        VehicleMixEntry(MOVES_VEHICLE_CLASS[t], fuel, age, share / total, moves_type=t)
        for t, fuel, age, share in entries
    )
