"""Road geometry of an IntersectionZoo city, in longitude/latitude, for the per-task benefit map (Figure 2).

IntersectionZoo's networks are local: each ``net.net.xml`` has ``projParameter="!"`` (no geographic
projection) and the signalised junction ``TL`` at the origin of its own metre grid. The city's
``summary.csv`` gives every intersection's latitude/longitude, so a net is placed on the map by putting
``TL`` at that position and converting metres east/north to degrees (equirectangular, exact to well under a
metre over an intersection's few hundred metres). The nets are drawn with their own axes as east/north; the
dataset does not say how each real intersection is rotated, so the legs are schematic in direction while
their lengths and the intersections' positions are real.

:func:`read_city_roads` reads every intersection of a city (a built-in dataset from the folder the env
extracts it to) in about a second.
"""

from __future__ import annotations

import csv
import io
import itertools
import math
import os
import xml.etree.ElementTree as ET
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from mrmel_sb3.ecodriving.datasets import DATASETS, dataset_path, is_dataset_name
from mrmel_sb3.ecodriving.intersectionzoo import NET_FILE, SUMMARY_FILE, TL_ID

#: metres per degree of latitude (WGS84 mean) and of longitude at the equator
M_PER_DEG_LAT = 111_132.0
M_PER_DEG_LON_EQUATOR = 111_320.0

Segment = tuple[tuple[float, float], tuple[float, float]]  # ((lon, lat), (lon, lat))


@dataclass
class IntersectionRoads:
    """One intersection's normal (non-internal) edges as straight lon/lat segments.

    :param latitude: latitude of the signalised junction (from ``summary.csv``)
    :param longitude: longitude of the signalised junction
    :param segments: every road of the net once (an edge and its reverse drawn as one)
    :param approaches: per approach letter, the path from its junction into ``TL`` (``X2TL`` [-> turn bay])
    """

    latitude: float
    longitude: float
    segments: list[Segment] = field(default_factory=list)
    approaches: dict[str, list[Segment]] = field(default_factory=dict)


def metres_to_lonlat(east: float, north: float, latitude: float, longitude: float) -> tuple[float, float]:
    """Longitude and latitude of a point ``east``/``north`` metres from (``latitude``, ``longitude``).

    :param east: metres east
    :param north: metres north
    :param latitude: reference latitude (degrees)
    :param longitude: reference longitude (degrees)
    """
    return (
        longitude + east / (M_PER_DEG_LON_EQUATOR * math.cos(math.radians(latitude))),
        latitude + north / M_PER_DEG_LAT,
    )


def parse_net(source: str | os.PathLike[str] | io.IOBase, latitude: float, longitude: float) -> IntersectionRoads:
    """Edges of one IntersectionZoo net, placed with its junction ``TL`` at (``latitude``, ``longitude``).

    :param source: path or binary file object of a ``net.net.xml``
    :param latitude: the intersection's latitude
    :param longitude: the intersection's longitude
    :raises ValueError: when the net has no junction ``TL``
    """
    junctions: dict[str, tuple[float, float]] = {}
    edges: list[tuple[str, str, str, str | None]] = []  # id, from, to, shape
    for _, elem in ET.iterparse(source, events=("end",)):  # type: ignore[arg-type]
        if elem.tag == "junction" and elem.get("type") != "internal":
            junctions[elem.get("id", "")] = (float(elem.get("x", "nan")), float(elem.get("y", "nan")))
        elif elem.tag == "edge" and elem.get("function") is None and elem.get("from") is not None:
            edges.append((elem.get("id", ""), elem.get("from", ""), elem.get("to", ""), elem.get("shape")))
        if elem.tag in ("edge", "junction", "connection", "tlLogic"):
            elem.clear()  # keep memory flat on large nets
    if TL_ID not in junctions:
        raise ValueError(f"net has no junction {TL_ID!r}")
    x0, y0 = junctions[TL_ID]

    def path(frm: str, to: str, shape: str | None) -> list[Segment]:
        if shape:
            pts = [tuple(float(v) for v in p.split(",")[:2]) for p in shape.split()]
        else:
            pts = [junctions[frm], junctions[to]]
        ll = [metres_to_lonlat(x - x0, y - y0, latitude, longitude) for x, y in pts]
        return list(itertools.pairwise(ll))

    roads = IntersectionRoads(latitude, longitude)
    seen: set[frozenset[str]] = set()
    for edge_id, frm, to, shape in edges:
        if frm not in junctions or to not in junctions:
            continue
        segs = path(frm, to, shape)
        if edge_id.endswith(f"2{TL_ID}") or edge_id.endswith(f"2{TL_ID}_intern"):
            roads.approaches.setdefault(edge_id.split("2", 1)[0], []).extend(segs)
        pair = frozenset((frm, to))
        if pair not in seen:  # an edge and its reverse share the road
            seen.add(pair)
            roads.segments.extend(segs)
    return roads


def _read_summary(text: str) -> dict[str, tuple[float, float]]:
    out: dict[str, tuple[float, float]] = {}
    for row in csv.DictReader(io.StringIO(text)):
        try:
            out.setdefault(str(row["intersection_id"]).strip(), (float(row["latitude"]), float(row["longitude"])))
        except (KeyError, TypeError, ValueError):
            continue
    return out


def _city_files(city: str | os.PathLike[str]) -> Iterator[tuple[str, bytes]]:
    """``(relative path, content)`` of the summary and every net of a city folder or built-in dataset.

    A built-in dataset is read from the folder the env extracts it to (:func:`dataset_path`).
    """
    root = dataset_path(str(city)) if is_dataset_name(city) else Path(city)
    if not root.is_dir():
        raise ValueError(f"road map: {city!r} is neither a built-in dataset ({', '.join(DATASETS)}) nor a folder")
    for path in [root / SUMMARY_FILE, *sorted(root.glob(f"*/{NET_FILE}"))]:
        if path.is_file():
            yield "/".join(path.parts[-2:]), path.read_bytes()


def read_city_roads(
    city: str | os.PathLike[str], intersections: set[str] | None = None
) -> dict[str, IntersectionRoads]:
    """Road segments of a city's intersections, keyed by intersection id (the folder name).

    :param city: a built-in dataset name (``"salt-lake-city"``) or an IntersectionZoo city folder with
        ``summary.csv``
    :param intersections: only these ids (default: all)
    :return: one entry per intersection that has a net and a position; empty when the city has no summary
    """
    nets: dict[str, bytes] = {}
    positions: dict[str, tuple[float, float]] = {}
    for rel, content in _city_files(city):
        folder, name = rel.rsplit("/", 1) if "/" in rel else ("", rel)
        if name == SUMMARY_FILE:
            positions = _read_summary(content.decode("utf-8"))
        elif intersections is None or folder in intersections:
            nets[folder] = content
    out: dict[str, IntersectionRoads] = {}
    for key in sorted(nets, key=lambda k: (0, int(k)) if k.isdigit() else (1, k)):
        if key in positions:
            lat, lon = positions[key]
            try:
                out[key] = parse_net(io.BytesIO(nets[key]), lat, lon)
            except (ET.ParseError, ValueError):  # a broken net is left off the map, not fatal to a figure
                continue
    return out


def roads_source(rows: Sequence[Mapping[str, str]]) -> str | None:
    """The city whose roads an evaluation's rows were scored on: the dataset of their ``scenario_source``
    (``<dataset>:<tasks>:<split>``) when it is a built-in dataset or an existing folder, else ``None``
    (synthetic profiles have no roads).

    :param rows: evaluation rows
    """
    for row in rows:
        dataset = str(row.get("scenario_source") or "").rsplit(":", 2)[0]
        if dataset and not dataset.startswith("profile") and (is_dataset_name(dataset) or Path(dataset).is_dir()):
            return dataset
    return None
