"""Import IntersectionZoo intersections as scenario contexts.

IntersectionZoo (MIT licence) publishes one folder per intersection with a ready SUMO network
``net.net.xml`` and ``inflows.txt``, plus a city-level ``summary.csv``. The network is used as-is (not
rebuilt); the context is derived from it:

- approaches: edges ``X2TL`` (X a letter); an approach that only has an exit ``TL2X`` has no lanes and
  is not an approach of the context (its exit stays a destination);
- lanes: lanes of the edge entering ``TL`` (after a turn bay ``X2TL_intern`` when there is one);
  speed limit: lane speed of ``X2TL``; length: distance between junctions X and ``TL`` (the dataset's
  ``lane_length``); grade: ``(z_TL - z_X) / length`` (the dataset's ``slope``);
- signal plan: the static program of ``TL`` with its link indices from the network's connections;
- demand: ``inflows.txt`` holds one AADT-per-lane value per approach *name* in alphabetical order,
  including approaches without lanes (their value is ignored). veh/h/lane = AADT × peak factor (0.084),
  capped at 900 (IntersectionZoo's training and evaluation values), on the lanes of ``X2TL`` (a turn bay's
  extra lane gets no demand of its own). Mapping by name (``inflow_mapping="name"``, the default) fixes the
  original code's shift of inflows when an approach has no lanes; ``inflow_mapping="intersectionzoo_zip"``
  reproduces it (IntersectionZoo zips the values with the approaches that have lanes, so the values of the
  approaches after a lane-less one move up). The two differ on 62 of the 1,048 Salt Lake City tasks
  (:func:`inflow_mapping_differences` lists them);
- turn shares: IntersectionZoo's rule by default (``turn_rule="intersectionzoo"``, see
  :meth:`~mrmel_sb3.ecodriving.context.ScenarioContext.exit_shares`), SUMO's direction labels as an option;
- fleet and drivers: IntersectionZoo's vehicle mix and per-trip human drivers by default
  (:mod:`~mrmel_sb3.ecodriving.drivers`); weather 20 °C (68 °F) and 46 %, IntersectionZoo's condition
  ``68_46`` of its benchmark emission;
- latitude and longitude: from ``summary.csv`` when present;
- tasks: IntersectionZoo's tasks are one approach of one intersection (``single_approach``): only that
  approach gets inflow. :func:`load_intersectionzoo` returns one context per approach with inflow
  (``tasks="approach"``, the default, named ``"<city>/<id>/<approach>"``) or one per intersection with
  inflow on every approach (``tasks="intersection"``).

Every leg count of the dataset is supported (2 to 6 legs, 1 to 5 approaches with lanes). A built-in dataset
is named instead of a folder (:mod:`~mrmel_sb3.ecodriving.datasets`, e.g. ``"salt-lake-city"``).
"""

from __future__ import annotations

import csv
import math
import os
import re
import warnings
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from pathlib import Path

from mrmel_sb3.ecodriving.context import (
    APPROACH_NAMES,
    DEFAULT_TURN_SHARES,
    DEMAND_CAP,
    PEAK_FACTOR,
    ApproachContext,
    ScenarioContext,
    SignalLink,
    SignalPhase,
    SignalPlan,
    VehicleMixEntry,
)
from mrmel_sb3.ecodriving.datasets import dataset_path, is_dataset_name
from mrmel_sb3.ecodriving.drivers import intersectionzoo_vehicle_mix

NET_FILE = "net.net.xml"
INFLOWS_FILE = "inflows.txt"
SUMMARY_FILE = "summary.csv"
TL_ID = "TL"
_IN = re.compile(rf"^([A-Z])2{TL_ID}$")
_OUT = re.compile(rf"^{TL_ID}2([A-Z])$")
#: How ``inflows.txt`` is matched to the approaches: by name (correct) or zipped as IntersectionZoo does.
INFLOW_MAPPINGS: tuple[str, ...] = ("name", "intersectionzoo_zip")


class UnsupportedIntersection(ValueError):
    """A well-formed intersection that a :class:`ScenarioContext` cannot represent (e.g. 5 legs)."""


def _natural_key(path: Path) -> tuple[int, int | str]:
    return (0, int(path.name)) if path.name.isdigit() else (1, path.name)


def find_intersections(path: str | os.PathLike[str]) -> list[Path]:
    """Intersection folders: the path itself when it holds a ``net.net.xml``, else its subfolders with one
    (or with an ``inflows.txt``).

    :param path: city folder or intersection folder
    :raises ValueError: when there is no intersection folder
    """
    root = Path(path)
    if not root.is_dir():
        raise ValueError(f"IntersectionZoo: folder {root} does not exist")
    if (root / NET_FILE).is_file():
        return [root]
    # a subfolder with only one of the two files is an intersection with a missing file (reported later)
    found = sorted(
        (p for p in root.iterdir() if p.is_dir() and ((p / NET_FILE).is_file() or (p / INFLOWS_FILE).is_file())),
        key=_natural_key,
    )
    if not found:
        raise ValueError(f"IntersectionZoo: folder {root} has no {NET_FILE} and no intersection subfolder with one")
    return found


def read_summary(city_folder: str | os.PathLike[str]) -> dict[str, tuple[float, float]]:
    """Latitude and longitude per intersection id from a city's ``summary.csv`` (empty when absent).

    :param city_folder: city folder
    :raises ValueError: when the file is malformed
    """
    path = Path(city_folder) / SUMMARY_FILE
    if not path.is_file():
        return {}
    out: dict[str, tuple[float, float]] = {}
    with path.open(newline="", encoding="utf-8") as f:
        reader = csv.DictReader(f)
        missing = {"intersection_id", "latitude", "longitude"} - set(reader.fieldnames or ())
        if missing:
            raise ValueError(f"IntersectionZoo {path.parent}: {SUMMARY_FILE} lacks column(s) {sorted(missing)}")
        for line, row in enumerate(reader, start=2):
            try:
                lat, lon = float(row["latitude"]), float(row["longitude"])
            except (TypeError, ValueError):
                raise ValueError(
                    f"IntersectionZoo {path.parent}: {SUMMARY_FILE} line {line} has a non-numeric latitude/longitude"
                ) from None
            out.setdefault(str(row["intersection_id"]).strip(), (lat, lon))
    return out


def read_inflows(folder: str | os.PathLike[str]) -> list[float]:
    """AADT-per-lane values of ``inflows.txt``, one per approach name in alphabetical order.

    :param folder: intersection folder
    :raises ValueError: missing file, non-numeric or negative values
    """
    folder = Path(folder)
    path = folder / INFLOWS_FILE
    if not path.is_file():
        raise ValueError(f"IntersectionZoo {folder}: missing file {INFLOWS_FILE}")
    values: list[float] = []
    for line, text in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1):
        if not text.strip():
            continue
        try:
            value = float(text)
        except ValueError:
            raise ValueError(
                f"IntersectionZoo {folder}: {INFLOWS_FILE} line {line} is not a number: {text.strip()!r}"
            ) from None
        if not math.isfinite(value) or value < 0:
            raise ValueError(f"IntersectionZoo {folder}: {INFLOWS_FILE} line {line} is {value}; must be a number >= 0")
        values.append(value)
    return values


def context_from_intersection(
    folder: str | os.PathLike[str],
    penetration: float = 0.0,
    *,
    city: str | None = None,
    location: tuple[float, float] | None = None,
    peak_factor: float = PEAK_FACTOR,
    demand_cap: float = DEMAND_CAP,
    turn_shares: tuple[float, float, float] = DEFAULT_TURN_SHARES,
    temperature: float = 20.0,
    humidity: float = 46.0,
    vehicle_mix: Sequence[VehicleMixEntry] | None = None,
    electric_share: float = 0.0,
    turn_rule: str = "intersectionzoo",
    drivers: str = "intersectionzoo",
    inflow_mapping: str = "name",
) -> ScenarioContext:
    """Context of one IntersectionZoo intersection folder (``net.net.xml`` + ``inflows.txt``).

    :param folder: intersection folder
    :param penetration: AV penetration rate
    :param city: city name (default: the parent folder's name)
    :param location: ``(latitude, longitude)``, e.g. from :func:`read_summary`
    :param peak_factor: AADT -> veh/h (0.084 peak, 0.055 off-peak)
    :param demand_cap: cap of the demand (veh/h/lane)
    :param turn_shares: (right, straight, left) shares
    :param temperature: air temperature (degC; 20 = IntersectionZoo's 68 degF)
    :param humidity: relative humidity (%; IntersectionZoo's benchmark condition 46)
    :param vehicle_mix: fleet composition (default: IntersectionZoo's fleet with MOVES types)
    :param electric_share: share of electric vehicles
    :param turn_rule: ``"intersectionzoo"`` (default) or ``"sumo_direction"``, see
        :meth:`~mrmel_sb3.ecodriving.context.ScenarioContext.exit_shares`
    :param drivers: ``"intersectionzoo"`` (default, per-trip calibrated drivers) or ``"lognormal"``
    :param inflow_mapping: ``"name"`` (default) or ``"intersectionzoo_zip"`` (IntersectionZoo's shift, for
        exact reproduction of its numbers)
    :raises ValueError: malformed files (the message names the folder and the file)
    :raises UnsupportedIntersection: well-formed but not representable (more than 4 legs, ...)
    """
    if inflow_mapping not in INFLOW_MAPPINGS:
        raise ValueError(
            f"context_from_intersection: inflow_mapping={inflow_mapping!r} is invalid; "
            f"allowed {', '.join(INFLOW_MAPPINGS)}"
        )
    folder = Path(folder).resolve()
    net_path = folder / NET_FILE
    where = f"IntersectionZoo {folder}: {NET_FILE}"
    if not net_path.is_file():
        raise ValueError(f"IntersectionZoo {folder}: missing file {NET_FILE}")
    try:
        root = ET.parse(net_path).getroot()
    except ET.ParseError as error:
        raise ValueError(f"{where} is not valid XML ({error})") from None
    junctions = {j.get("id"): j for j in root.iter("junction")}
    if TL_ID not in junctions:
        raise ValueError(f"{where} has no junction {TL_ID!r}")
    logic = next((t for t in root.iter("tlLogic") if t.get("id") == TL_ID), None)
    if logic is None:
        raise ValueError(f"{where} has no tlLogic {TL_ID!r} (the central junction is not signalised)")
    edges = {e.get("id"): e for e in root.iter("edge") if e.get("function") != "internal"}
    incoming = sorted(m.group(1) for eid in edges if (m := _IN.match(eid or "")))
    outgoing = sorted(m.group(1) for eid in edges if (m := _OUT.match(eid or "")))
    names = sorted(set(incoming) | set(outgoing))
    unsupported = sorted(set(names) - set(APPROACH_NAMES))
    if unsupported:
        raise UnsupportedIntersection(f"{where} has legs {unsupported}; supported legs are {', '.join(APPROACH_NAMES)}")
    if not incoming:
        raise UnsupportedIntersection(f"{where} has no approach with lanes (no edge X2{TL_ID})")

    # edge chains X2TL [-> X2TL_intern ...] -> TL
    outgoing_of: dict[str, set[str]] = {}
    connections = list(root.iter("connection"))
    for c in connections:
        if c.get("from") in edges and c.get("to") in edges:
            outgoing_of.setdefault(c.get("from", ""), set()).add(c.get("to", ""))
    edge_to_approach: dict[str, str] = {}
    approaches: list[ApproachContext] = []
    inflows = read_inflows(folder)
    if len(inflows) != len(names):
        raise ValueError(
            f"IntersectionZoo {folder}: {INFLOWS_FILE} has {len(inflows)} line(s); expected {len(names)}, "
            f"one per approach {', '.join(names)} (0 for an approach without lanes)"
        )
    # IntersectionZoo's zip: the values in order, to the approaches with lanes (a lane-less one shifts the rest)
    aadt = dict(zip(names, inflows)) if inflow_mapping == "name" else dict(zip(incoming, inflows))
    tl = junctions[TL_ID]
    for name in incoming:
        chain = [f"{name}2{TL_ID}"]
        while edges[chain[-1]].get("to") != TL_ID:
            nxt = sorted(outgoing_of.get(chain[-1], set()))
            if len(nxt) != 1 or len(chain) > 5:
                raise ValueError(f"{where}: approach edge {chain[-1]} does not lead to junction {TL_ID}")
            chain.append(nxt[0])
        edge_to_approach.update(dict.fromkeys(chain, name))
        node = junctions.get(edges[chain[0]].get("from"))
        if node is None:
            raise ValueError(f"{where}: edge {chain[0]} starts at an unknown junction")
        lanes = list(edges[chain[-1]].iter("lane"))
        first_lanes = list(edges[chain[0]].iter("lane"))
        try:
            dx = float(node.get("x", "nan")) - float(tl.get("x", "nan"))
            dy = float(node.get("y", "nan")) - float(tl.get("y", "nan"))
            length = math.hypot(dx, dy)
            grade = (float(tl.get("z", "0")) - float(node.get("z", "0"))) / length
            speed = max(float(lane.get("speed", "nan")) for lane in first_lanes)
        except (ValueError, ZeroDivisionError):
            raise ValueError(f"{where}: approach {name} has a malformed junction position or lane speed") from None
        demand = min(aadt[name] * peak_factor, demand_cap)
        try:
            approaches.append(
                ApproachContext(
                    name=name,
                    lanes=len(lanes),
                    length=round(length, 3),
                    speed_limit=round(speed, 4),
                    grade=round(grade, 6),
                    demand=round(demand, 3),
                )
            )
        except ValueError as error:
            raise UnsupportedIntersection(f"{where}: {error}") from None

    # signal links, by link index
    by_index: dict[int, SignalLink] = {}
    for c in connections:
        if c.get("tl") != TL_ID:
            continue
        frm, to = c.get("from", ""), c.get("to", "")
        target = _OUT.match(to)
        if frm not in edge_to_approach or target is None:
            raise ValueError(f"{where}: signal connection {frm} -> {to} is not an approach -> exit link")
        try:
            index = int(c.get("linkIndex", ""))
            link = SignalLink(
                approach=edge_to_approach[frm],
                direction=c.get("dir", "s"),
                from_lane=int(c.get("fromLane", "")),
                to_approach=target.group(1),
                to_lane=int(c.get("toLane", "")),
            )
        except ValueError as error:
            raise ValueError(f"{where}: malformed signal connection {frm} -> {to} ({error})") from None
        if index in by_index:
            raise UnsupportedIntersection(f"{where}: link index {index} of {TL_ID} controls several connections")
        by_index[index] = link
    if sorted(by_index) != list(range(len(by_index))):
        raise ValueError(f"{where}: link indices of {TL_ID} are not 0..{len(by_index) - 1}")
    try:
        phases = tuple(SignalPhase(float(p.get("duration", "")), p.get("state", "")) for p in logic.iter("phase"))
        cycle = sum(p.duration for p in phases)
        offset = float(logic.get("offset", "0")) % cycle if cycle > 0 else 0.0
        signal = SignalPlan(phases, tuple(by_index[i] for i in range(len(by_index))), offset)
    except (ValueError, TypeError) as error:
        raise ValueError(f"{where}: malformed tlLogic {TL_ID!r} ({error})") from None

    city = city if city is not None else folder.parent.name
    latitude, longitude = location if location is not None else (None, None)
    try:
        return ScenarioContext(
            name=f"{city}/{folder.name}",
            approaches=tuple(approaches),
            signal=signal,
            turn_shares=tuple(turn_shares),  # type: ignore[arg-type]
            penetration=penetration,
            temperature=temperature,
            humidity=humidity,
            vehicle_mix=tuple(intersectionzoo_vehicle_mix() if vehicle_mix is None else vehicle_mix),
            electric_share=electric_share,
            turn_rule=turn_rule,
            drivers=drivers,
            net_file=str(net_path),
            city=city,
            intersection_id=folder.name,
            latitude=latitude,
            longitude=longitude,
        )
    except ValueError as error:
        raise UnsupportedIntersection(f"{where}: {error}") from None


TASKS = ("approach", "intersection")


def load_intersectionzoo(
    path: str | os.PathLike[str],
    penetration: float = 0.0,
    *,
    tasks: str = "approach",
    skip_unsupported: bool = True,
    cache_dir: str | os.PathLike[str] | None = None,
    **kwargs: object,
) -> list[ScenarioContext]:
    """Contexts of a city folder (or of one intersection folder, or of a built-in dataset by name).

    :param path: city folder with intersection subfolders (and optionally ``summary.csv``), one
        intersection folder (``summary.csv`` is then looked up in its parent), or the name of a built-in
        dataset (``"salt-lake-city"``, see :mod:`~mrmel_sb3.ecodriving.datasets`)
    :param penetration: AV penetration rate of every scenario
    :param tasks: ``"approach"``: one task per approach with inflow, only that approach gets inflow
        (IntersectionZoo's and the paper's tasks); ``"intersection"``: one task per intersection with inflow
        on every approach
    :param skip_unsupported: skip intersections a context cannot represent (named together in one warning)
        instead of raising; malformed files always raise
    :param cache_dir: where a built-in dataset is extracted (default: the builder's cache)
    :param kwargs: options of :func:`context_from_intersection` (``peak_factor``, ``demand_cap``,
        ``turn_shares``, ``temperature``, ``humidity``, ``vehicle_mix``, ``electric_share``, ``turn_rule``,
        ``drivers``, ``inflow_mapping``)
    :return: contexts, in natural order of the intersection ids (then approaches)
    """
    if tasks not in TASKS:
        raise ValueError(f"load_intersectionzoo: tasks={tasks!r} is invalid; allowed {', '.join(map(repr, TASKS))}")
    label = str(path)
    if is_dataset_name(path):
        kwargs.setdefault("city", label)  # not the extraction folder's name
        path = dataset_path(str(path), cache_dir=cache_dir)
    folders = find_intersections(path)
    contexts: list[ScenarioContext] = []
    summaries: dict[Path, dict[str, tuple[float, float]]] = {}
    skipped: list[str] = []
    for folder in folders:
        city_folder = folder.resolve().parent
        if city_folder not in summaries:
            summaries[city_folder] = read_summary(city_folder)
        try:
            context = context_from_intersection(
                folder,
                penetration,
                location=summaries[city_folder].get(folder.name),
                **kwargs,  # type: ignore[arg-type]
            )
        except UnsupportedIntersection as error:
            if not skip_unsupported:
                raise
            skipped.append(f"{folder.name} ({error})")
            continue
        if tasks == "intersection":
            contexts.append(context)
            continue
        for approach in context.approaches:
            if approach.demand > 0:  # an approach without inflow is no task
                contexts.append(context.replace(name=f"{context.name}/{approach.name}", task_approach=approach.name))
    if skipped:
        warnings.warn(
            f"IntersectionZoo {label}: skipped {len(skipped)} unsupported intersection(s): {'; '.join(skipped)}",
            stacklevel=2,
        )
    if not contexts:
        raise ValueError(f"IntersectionZoo {label}: no supported intersection")
    return contexts


def inflow_mapping_differences(
    path: str | os.PathLike[str], cache_dir: str | os.PathLike[str] | None = None
) -> list[str]:
    """Tasks whose demand differs between ``inflow_mapping="name"`` and IntersectionZoo's ``"intersectionzoo_zip"``.

    :param path: as in :func:`load_intersectionzoo` (e.g. ``"salt-lake-city"``)
    :param cache_dir: where a built-in dataset is extracted
    :return: task names ``"<city>/<id>/<approach>"`` of approaches with inflow under either mapping whose
        demand differs
    """
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the unsupported intersections are named by load_intersectionzoo
        by_name, zipped = (
            load_intersectionzoo(path, tasks="intersection", cache_dir=cache_dir, inflow_mapping=m)
            for m in INFLOW_MAPPINGS
        )
    out: list[str] = []
    for a, b in zip(by_name, zipped):
        out.extend(
            f"{a.name}/{x.name}"
            for x, y in zip(a.approaches, b.approaches)
            if x.demand != y.demand and (x.demand > 0 or y.demand > 0)
        )
    return out
