"""Turn a :class:`~mrmel_sb3.ecodriving.context.ScenarioContext` into SUMO files (network + demand).

The network is written as plain XML (nodes, edges, connections, traffic-light logic) and converted by
SUMO's own ``netconvert``. It follows IntersectionZoo's topology and naming so that the simulation handles
generated and imported scenarios alike:

- central signalised junction ``TL`` at the origin (z = 0), static program = the context's signal plan,
  link indices exactly as in :attr:`SignalPlan.links`;
- approach X (A north, B east, C south, D west) is the edge ``X2TL`` from junction X, its exit ``TL2X``;
  the approach length is the node distance X-TL (as IntersectionZoo's ``lane_length``), the grade is
  encoded in the z coordinate of X;
- X is fed by two upstream edges: ``XB2X`` straight on (90 % of the traffic) and ``XA2X`` turning in from
  the side (10 %), each :data:`FEEDER_LENGTH` long, flat, every lane connected to the same lane of ``X2TL``.
  IntersectionZoo makes X a signalised "ghost" junction with more legs; here X is a plain priority
  junction (its only outgoing edge is ``X2TL``, so it only merges the two feeders).

Demand, as IntersectionZoo builds it: per approach, one Poisson arrival process per (route, depart lane) at
``demand × feeder share × exit share`` veh/h, on every lane of ``X2TL`` (a turn bay ``X2TL_intern`` adds a
lane at the stop line, not to the demand), departing from that lane of the feeder at 5 m/s; feeder shares
10 % (A) / 90 % (B); exit shares by the context's turn rule
(:meth:`~mrmel_sb3.ecodriving.context.ScenarioContext.exit_shares`). Each vehicle is an AV with
probability ``penetration``, its vehicle category comes from the vehicle mix (electric with probability
``electric_share``). Human drivers: with ``drivers="intersectionzoo"`` one vType per trip from
IntersectionZoo's calibrated tables (:mod:`~mrmel_sb3.ecodriving.drivers`); with ``"lognormal"``
:data:`HUMAN_DRIVERS` drivers per category with IDM parameters sampled around the passenger-car values.

Identifiers in the route file (the simulation may rely on them):

- route ``"{X}{F}_{Y}"``: from feeder ``XF2X`` of approach X (F = ``A`` or ``B``) through ``X2TL`` to the
  exit ``TL2Y``, e.g. ``"AB_C"`` = ``AB2A A2TL TL2C``;
- vehicle ``"{route}_{depart lane}.{k}"``, e.g. ``"AB_C_1.17"``;
- vType ``human_<class>_<fuel>_<age>y_<driver>`` or ``av_<class>_<fuel>_<age>y`` (see :func:`make_vtypes`);
  with IntersectionZoo's drivers ``human_<vehicle id>`` (one per trip) and ``av_<moves type>_<fuel>_<age>y``.

Files are cached by content hash in :func:`default_cache_dir` and written atomically (temp file +
rename), so concurrent worker processes can build the same scenario at the same time.
"""

from __future__ import annotations

import math
import os
import subprocess
import tempfile
import uuid
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from xml.sax.saxutils import quoteattr

import numpy as np

from mrmel_sb3.ecodriving.context import (  # noqa: F401  (emission_class is re-exported)
    APPROACH_NAMES,
    GENERATED_APPROACH_NAMES,
    REFERENCE_YEAR,
    ScenarioContext,
    SignalPhase,
    _hash,
    emission_class,
)
from mrmel_sb3.ecodriving.drivers import AV_VTYPE, IDM_COLUMNS, IDM_TABLE, LENGTHS, idm_table
from mrmel_sb3.ecodriving.sumo_home import ensure_sumo_home, sumo_binary, sumo_version

ensure_sumo_home()

#: Bump when the generated files change for the same context (4: IntersectionZoo's turn rule, demand lanes and
#: drivers; caches of older builders are never reused).
BUILDER_VERSION = 4
#: Length of the feeder edges ``XA2X`` and ``XB2X`` of generated networks (m).
FEEDER_LENGTH = 100.0
#: Lane width of generated networks (m), as in IntersectionZoo.
LANE_WIDTH = 3.2
#: Share of an approach's traffic departing from feeder A and B (IntersectionZoo: 10 % / 90 %).
FEEDER_SHARES: dict[str, float] = {"A": 0.1, "B": 0.9}
DEPART_SPEED = 5.0  # m/s
#: Number of distinct human drivers (IDM parameter sets) per vehicle category.
HUMAN_DRIVERS = 10
#: Further netconvert options of generated networks (part of the network cache key).
NETCONVERT_OPTIONS: tuple[str, ...] = (
    "--no-turnarounds", "true",
    "--junctions.corner-detail", "5",
    "--offset.disable-normalization", "true",
    "--tls.discard-simple", "false",
    "--no-warnings", "true",
)  # fmt: skip
#: Environment variable overriding the cache directory.
CACHE_ENV = "MRMEL_SB3_CACHE"

# MOVES source type of a vehicle class without one (the NeuralMOVES default, for the driver table)
_MOVES_OF_CLASS = {"passenger": 21, "delivery": 32, "truck": 32, "bus": 42}
_UNIT = {"A": (0.0, 1.0), "B": (1.0, 0.0), "C": (0.0, -1.0), "D": (-1.0, 0.0)}

# Nominal IDM parameters per vehicle class: accel (m/s2), decel (m/s2), tau (s), minGap (m), length (m).
# Passenger cars: IntersectionZoo's calibrated means; the heavier classes are our own plausible values.
_NOMINAL: dict[str, dict[str, float]] = {
    "passenger": {"accel": 0.74, "decel": 1.67, "tau": 0.3, "min_gap": 2.2, "length": 5.0},
    "delivery": {"accel": 0.65, "decel": 1.6, "tau": 0.4, "min_gap": 2.5, "length": 6.5},
    "truck": {"accel": 0.45, "decel": 1.4, "tau": 0.6, "min_gap": 3.0, "length": 7.1},
    "bus": {"accel": 0.5, "decel": 1.4, "tau": 0.6, "min_gap": 3.0, "length": 12.0},
}
# IntersectionZoo's AV vType (IDM, speedFactor 1): it can accelerate and brake beyond a human driver while
# SUMO's safe speed still holds. With the human vType an AV could never be faster than a human: SUMO's safe
# speed for an IDM vehicle already contains its (human) IDM acceleration. Heavier AV classes keep their length.
AV_PARAMS: dict[str, float] = {"accel": 2.6, "decel": 4.5, "tau": 1.0, "min_gap": 2.0}
# Per-driver spread (log-normal sigma) of the human IDM parameters.
_SPREAD = {"accel": 0.15, "decel": 0.15, "tau": 0.2, "min_gap": 0.15}


@dataclass(frozen=True)
class VTypeInfo:
    """What the simulation needs to know about a vehicle type of a built scenario.

    :param is_av: controlled by the policy (vType id starts with ``av``) or a human IDM driver (``human``)
    :param vehicle_class: SUMO vClass (``passenger``, ``delivery``, ``truck``, ``bus``)
    :param fuel: ``gasoline``, ``diesel`` or ``electric``
    :param age: vehicle age (years)
    :param emission_class: SUMO emission class, e.g. ``HBEFA4/PC_petrol_Euro-5`` (``Zero`` if electric)
    :param electric: battery-electric vehicle
    :param accel: IDM maximal acceleration (m/s2)
    :param decel: IDM comfortable deceleration (m/s2)
    :param tau: IDM desired time headway (s)
    :param min_gap: IDM minimal gap (m)
    :param length: vehicle length (m)
    :param moves_type: MOVES source type (``None``: derived from the vehicle class by the emission model)
    """

    is_av: bool
    vehicle_class: str
    fuel: str
    age: int
    emission_class: str
    electric: bool
    accel: float
    decel: float
    tau: float
    min_gap: float
    length: float
    moves_type: int | None = None


@dataclass(frozen=True)
class BuiltScenario:
    """SUMO files of one scenario for one seed and horizon.

    :param context: the scenario context
    :param net_file: SUMO network (``.net.xml``)
    :param route_file: vehicle types, routes and vehicles (``.rou.xml``)
    :param additional_files: further SUMO additional files to load (none for now)
    :param vtypes: information on every vType of the route file, by vType id
    :param seed: demand seed
    :param horizon: last departure time bound (s)
    :param tl_id: id of the central traffic light
    :param approach_edges: per approach, the incoming edges from the ghost junction to ``TL``
        (``("A2TL",)`` or ``("A2TL", "A2TL_intern")`` with a turn bay)
    :param exit_edges: per exit approach, the edge ``TL2X``
    """

    context: ScenarioContext
    net_file: Path
    route_file: Path
    additional_files: tuple[Path, ...]
    vtypes: dict[str, VTypeInfo]
    seed: int
    horizon: float
    tl_id: str = "TL"
    approach_edges: dict[str, tuple[str, ...]] = field(default_factory=dict)
    exit_edges: dict[str, str] = field(default_factory=dict)

    def sumo_args(self) -> list[str]:
        """Command-line arguments loading these files (``-n``, ``-r`` and ``-a``)."""
        args = ["-n", str(self.net_file), "-r", str(self.route_file)]
        if self.additional_files:
            args += ["-a", ",".join(str(p) for p in self.additional_files)]
        return args


# --- cache --------------------------------------------------------------------------------------------


def default_cache_dir() -> Path:
    """Cache directory: ``$MRMEL_SB3_CACHE`` when set, else ``~/.cache/mrmel-sb3``."""
    env = os.environ.get(CACHE_ENV)
    return Path(env).expanduser() if env else Path.home() / ".cache" / "mrmel-sb3"


def _resolve_cache(cache_dir: str | os.PathLike[str] | None) -> Path:
    root = Path(cache_dir).expanduser() if cache_dir is not None else default_cache_dir()
    root.mkdir(parents=True, exist_ok=True)
    return root


def _atomic_write(path: Path, text: str) -> None:
    # another process may write the same file at the same time: write aside, then rename (atomic on POSIX)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{uuid.uuid4().hex}.tmp")
    try:
        tmp.write_text(text, encoding="utf-8")
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def demand_seed(context: ScenarioContext) -> int:
    """Seed of a context's random draws that shape its traffic: everything but the penetration and the path.

    Neither the AV penetration (common random numbers: the same human drivers and arrivals at every
    penetration) nor where the network file lies (an IntersectionZoo dataset extracted into another cache
    folder gives the same traffic) may change the traffic.

    :param context: the scenario context
    """
    data = context.to_dict()
    data.pop("penetration")
    data.pop("net_file")
    return int(_hash(data), 16)


def _stem(vehicle_class: str, moves_type: int | None, fuel: str, age: int) -> str:
    # the MOVES type tells a passenger car (21) from a passenger truck (31), both ``passenger``
    return f"{vehicle_class}{moves_type or ''}_{fuel}_{age}y"


def make_vtypes(context: ScenarioContext) -> dict[str, VTypeInfo]:
    """The vehicle types of a context's demand that do not depend on the trips (deterministic from the context).

    Per vehicle-mix entry (and its electric variant when ``electric_share > 0``) one AV type
    ``av_<class>[<moves type>]_<fuel>_<age>y``: IntersectionZoo's AV parameters (:data:`AV_PARAMS`; with
    ``drivers="intersectionzoo"`` its whole ``RL_VEHICLE``, length 5 m). With ``drivers="lognormal"`` also
    :data:`HUMAN_DRIVERS` human types ``human_<class>[<moves type>]_<fuel>_<age>y_<k>`` with sampled IDM
    parameters; IntersectionZoo's human drivers are one vType per trip, made with the routes
    (:attr:`BuiltScenario.vtypes` has them all).

    :param context: the scenario context
    :return: vType id -> info, in a fixed order
    """
    rng = np.random.default_rng(demand_seed(context))  # the same human drivers at every penetration
    izoo = context.drivers == "intersectionzoo"
    out: dict[str, VTypeInfo] = {}
    for entry in context.vehicle_mix:
        variants = [False, True] if context.electric_share > 0 else [False]
        for electric in variants:
            fuel = "electric" if electric else entry.fuel
            stem = _stem(entry.vehicle_class, entry.moves_type, fuel, entry.age)
            nominal = _NOMINAL[entry.vehicle_class]
            common: dict[str, Any] = {
                "vehicle_class": entry.vehicle_class,
                "fuel": fuel,
                "age": entry.age,
                "emission_class": emission_class(
                    entry.vehicle_class, entry.fuel, entry.age, electric, moves_type=entry.moves_type
                ),
                "electric": electric,
                "moves_type": entry.moves_type,
            }
            if not izoo:
                for k in range(HUMAN_DRIVERS):
                    params: dict[str, Any] = {
                        key: round(float(nominal[key] * np.clip(np.exp(sigma * rng.standard_normal()), 0.5, 2.0)), 3)
                        for key, sigma in _SPREAD.items()
                    }
                    out[f"human_{stem}_{k}"] = VTypeInfo(is_av=False, **common, **params, length=nominal["length"])
                av: dict[str, Any] = {**AV_PARAMS, "length": nominal["length"]}
            else:
                av = dict(AV_VTYPE)
            out[f"av_{stem}"] = VTypeInfo(is_av=True, **common, **av)
    return out


def _vtype_xml(vtype_id: str, info: VTypeInfo, izoo: bool) -> str:
    attrs = {
        "id": vtype_id,
        # IntersectionZoo leaves every vType at SUMO's default class (passenger): its buses and trucks get the
        # passenger defaults of the attributes not set here (speedDev, maxSpeed, lane permissions)
        "vClass": "passenger" if izoo else info.vehicle_class,
        "emissionClass": info.emission_class,
        "carFollowModel": "IDM",
        "accel": f"{info.accel:g}",
        "decel": f"{info.decel:g}",
        "tau": f"{info.tau:g}",
        "minGap": f"{info.min_gap:g}",
        "length": f"{info.length:g}",
    }
    if izoo:
        attrs.update(speedFactor="1")  # SUMO's default speedDev (0.1) stays, for humans and AVs alike
    elif info.is_av:
        attrs.update(speedFactor="1", speedDev="0")  # the policy sets the speed; no hidden speed spread
    return "    <vType " + " ".join(f"{k}={quoteattr(v)}" for k, v in attrs.items()) + "/>"


# --- network ------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class NetTopology:
    """What the demand generator needs from a network around ``TL``.

    :param approach_edges: per approach with lanes, incoming edges from junction X to ``TL``
    :param exit_edges: per exit, the edge ``TL2X``
    :param feeders: per approach, feeder letter (``"A"``, ``"B"``...) -> (edge id, lanes connected to the approach)
    :param approach_lanes: per approach, the lanes of ``X2TL`` (without the lane a turn bay adds)
    """

    approach_edges: dict[str, tuple[str, ...]]
    exit_edges: dict[str, str]
    feeders: dict[str, dict[str, tuple[str, tuple[int, ...]]]]
    approach_lanes: dict[str, int] = field(default_factory=dict)


def read_topology(net_file: str | Path, tl_id: str = "TL") -> NetTopology:
    """Find approaches, exits and feeders in a network that follows the IntersectionZoo naming.

    :param net_file: SUMO network
    :param tl_id: central junction id
    :raises ValueError: when the network does not follow the naming (no ``X2TL``...)
    """
    root = ET.parse(net_file).getroot()
    edges = {e.get("id", ""): e for e in root.iter("edge") if e.get("function") != "internal"}
    by_to: dict[str, list[str]] = {}
    for eid, e in edges.items():
        by_to.setdefault(e.get("to", ""), []).append(eid)
    lanes_to: dict[tuple[str, str], set[int]] = {}
    for c in root.iter("connection"):
        lanes_to.setdefault((c.get("from", ""), c.get("to", "")), set()).add(int(c.get("fromLane", "0")))
    approach_edges: dict[str, tuple[str, ...]] = {}
    exit_edges: dict[str, str] = {}
    feeders: dict[str, dict[str, tuple[str, tuple[int, ...]]]] = {}
    approach_lanes: dict[str, int] = {}
    for name in APPROACH_NAMES:
        if f"{tl_id}2{name}" in edges:
            exit_edges[name] = f"{tl_id}2{name}"
        first = f"{name}2{tl_id}"
        if first not in edges:
            continue
        chain = [first]
        while edges[chain[-1]].get("to") != tl_id:  # turn bays: X2TL -> X2TL_intern -> TL
            nxt = [t for (f, t) in lanes_to if f == chain[-1] and t in edges]
            if len(nxt) != 1 or len(chain) > 5:
                raise ValueError(f"network {net_file}: approach edge {chain[-1]} does not lead to {tl_id}")
            chain.append(nxt[0])
        approach_edges[name] = tuple(chain)
        approach_lanes[name] = sum(1 for _ in edges[first].iter("lane"))
        node = edges[first].get("from", "")
        feeders[name] = {}
        for eid in sorted(by_to.get(node, [])):
            letter = eid[len(name) : len(name) + 1]
            if eid == f"{name}{letter}2{name}" and (eid, first) in lanes_to:
                feeders[name][letter] = (eid, tuple(sorted(lanes_to[(eid, first)])))
    if not approach_edges:
        raise ValueError(f"network {net_file}: no approach edge X2{tl_id} (X in {', '.join(APPROACH_NAMES)})")
    return NetTopology(approach_edges, exit_edges, feeders, approach_lanes)


def _network_files(context: ScenarioContext) -> dict[str, str]:
    """Plain-XML inputs of netconvert for a generated network."""
    names = context.approach_names
    if not (3 <= len(names) <= 4 and set(names) <= set(GENERATED_APPROACH_NAMES)):
        raise ValueError(
            f"ScenarioContext {context.name!r}: approaches {list(names)} cannot be generated; generated networks "
            f"have 3 or 4 of {', '.join(GENERATED_APPROACH_NAMES)} (give net_file for other layouts)"
        )
    nodes = ['    <node id="TL" x="0" y="0" z="0" type="traffic_light" tl="TL"/>']
    edges: list[str] = []
    connections: list[str] = []
    exits: dict[str, int] = {a.name: a.lanes for a in context.approaches}
    for link in context.signal.links:
        exits[link.to_approach] = max(exits.get(link.to_approach, 1), link.to_lane + 1)
    missing = sorted(set(exits) - set(context.approach_names))
    if missing:
        raise ValueError(
            f"ScenarioContext {context.name!r}: signal links lead to missing approach(es) {missing}; "
            "generated networks only have exits towards present approaches"
        )
    for a in context.approaches:
        ux, uy = _UNIT[a.name]
        z = -a.grade * a.length  # TL at z = 0, uphill towards TL means X lies lower
        x, y = ux * a.length, uy * a.length
        fa = (x - uy * FEEDER_LENGTH, y + ux * FEEDER_LENGTH)  # side feeder: rotate the unit vector by +90 deg
        fb = (x + ux * FEEDER_LENGTH, y + uy * FEEDER_LENGTH)  # straight-on feeder
        n = a.name
        nodes.append(f'    <node id="{n}" x="{x:.2f}" y="{y:.2f}" z="{z:.3f}" type="priority"/>')
        nodes.append(f'    <node id="{n}A" x="{fa[0]:.2f}" y="{fa[1]:.2f}" z="{z:.3f}"/>')
        nodes.append(f'    <node id="{n}B" x="{fb[0]:.2f}" y="{fb[1]:.2f}" z="{z:.3f}"/>')
        speed = f"{a.speed_limit:.4f}"
        for eid, frm, to, lanes, prio in (
            (f"{n}2TL", n, "TL", a.lanes, 2),
            (f"TL2{n}", "TL", n, exits[n], 2),
            (f"{n}A2{n}", f"{n}A", n, a.lanes, 1),
            (f"{n}B2{n}", f"{n}B", n, a.lanes, 2),
        ):
            edges.append(
                f'    <edge id="{eid}" from="{frm}" to="{to}" numLanes="{lanes}" speed="{speed}" priority="{prio}"/>'
            )
        for feeder in (f"{n}A2{n}", f"{n}B2{n}"):
            connections.extend(
                f'    <connection from="{feeder}" to="{n}2TL" fromLane="{i}" toLane="{i}"/>' for i in range(a.lanes)
            )
    tl_connections: list[str] = []
    for i, link in enumerate(context.signal.links):
        attrs = (
            f'from="{link.approach}2TL" to="TL2{link.to_approach}" fromLane="{link.from_lane}" toLane="{link.to_lane}"'
        )
        connections.append(f"    <connection {attrs}/>")
        tl_connections.append(f'    <connection {attrs} tl="TL" linkIndex="{i}"/>')
    phases = "\n".join(f'        <phase duration="{p.duration:g}" state="{p.state}"/>' for p in context.signal.phases)
    tll = (
        f'<tlLogics>\n    <tlLogic id="TL" type="static" programID="0" offset="{context.signal.offset:g}">\n'
        f"{phases}\n    </tlLogic>\n" + "\n".join(tl_connections) + "\n</tlLogics>\n"
    )
    return {
        "nod.xml": "<nodes>\n" + "\n".join(nodes) + "\n</nodes>\n",
        "edg.xml": "<edges>\n" + "\n".join(edges) + "\n</edges>\n",
        "con.xml": "<connections>\n" + "\n".join(connections) + "\n</connections>\n",
        "tll.xml": tll,
    }


def network_key(context: ScenarioContext) -> str:
    """Cache key of a generated network: what shapes it, the builder version and the SUMO version."""
    return _hash(
        [context.network_key(), BUILDER_VERSION, FEEDER_LENGTH, LANE_WIDTH, NETCONVERT_OPTIONS, sumo_version()]
    )


def build_network(context: ScenarioContext, cache_dir: str | os.PathLike[str] | None = None) -> Path:
    """SUMO network of a context: the dataset's net for imported contexts, else generated by netconvert.

    :param context: the scenario context
    :param cache_dir: cache directory (default :func:`default_cache_dir`)
    :return: path of the ``.net.xml``
    """
    if context.net_file is not None:
        path = Path(context.net_file)
        if not path.is_file():
            raise ValueError(f"ScenarioContext {context.name!r}: net_file={str(path)!r} does not exist")
        return path
    out_dir = _resolve_cache(cache_dir) / "net"
    out_dir.mkdir(parents=True, exist_ok=True)
    target = out_dir / f"{network_key(context)}.net.xml"
    if target.is_file():
        return target
    inputs = _network_files(context)
    with tempfile.TemporaryDirectory(dir=out_dir, prefix=".build-") as tmp:
        for suffix, text in inputs.items():
            Path(tmp, f"in.{suffix}").write_text(text, encoding="utf-8")
        out = Path(tmp, "out.net.xml")
        cmd = [
            sumo_binary("netconvert"),
            "--node-files", str(Path(tmp, "in.nod.xml")),
            "--edge-files", str(Path(tmp, "in.edg.xml")),
            "--connection-files", str(Path(tmp, "in.con.xml")),
            "--tllogic-files", str(Path(tmp, "in.tll.xml")),
            "--output-file", str(out),
            "--default.lanewidth", f"{LANE_WIDTH}",
            *NETCONVERT_OPTIONS,
        ]  # fmt: skip
        result = subprocess.run(cmd, capture_output=True, text=True, check=False)
        if result.returncode != 0 or not out.is_file():
            tail = " | ".join((result.stderr or result.stdout).strip().splitlines()[-3:])
            raise RuntimeError(f"netconvert failed for scenario {context.name!r}: {tail}")
        _check_program(out, context)
        os.replace(out, target)
    return target


def _check_program(net_file: Path, context: ScenarioContext) -> None:
    # netconvert must keep our program and link indices; a mismatch would silently mislabel phases
    root = ET.parse(net_file).getroot()
    logic = next((t for t in root.iter("tlLogic") if t.get("id") == "TL"), None)
    phases = (
        []
        if logic is None
        else [SignalPhase(float(p.attrib["duration"]), p.attrib["state"]) for p in logic.iter("phase")]
    )
    if phases != list(context.signal.phases):
        raise RuntimeError(f"netconvert changed the signal program of scenario {context.name!r}")
    links = {
        int(c.attrib["linkIndex"]): (c.get("from"), c.get("to"), int(c.attrib["fromLane"]), int(c.attrib["toLane"]))
        for c in root.iter("connection")
        if c.get("tl") == "TL"
    }
    wanted = {
        i: (f"{k.approach}2TL", f"TL2{k.to_approach}", k.from_lane, k.to_lane)
        for i, k in enumerate(context.signal.links)
    }
    if links != wanted:
        raise RuntimeError(f"netconvert changed the signal links of scenario {context.name!r}")


# --- demand -------------------------------------------------------------------------------------------


def _route_key(context: ScenarioContext, seed: int, horizon: float) -> str:
    extra: list[object] = [BUILDER_VERSION, seed, horizon]
    if context.net_file is not None:  # the routes depend on the dataset net's feeders
        stat = os.stat(context.net_file)
        extra += [stat.st_size, stat.st_mtime_ns]
    return f"{context.content_hash()}-s{seed}-h{horizon:g}-{_hash(extra)[:8]}"


def _routes_xml(
    context: ScenarioContext, topology: NetTopology, seed: int, horizon: float
) -> tuple[str, dict[str, VTypeInfo]]:
    """The route file's text and every vType it declares."""
    # The stream ignores the penetration: the same scenario and seed give the same arrivals, routes, vehicles
    # and human drivers at every penetration (common random numbers), and the AVs at a lower penetration are a
    # subset of those at a higher one (is_av = u < p on the same u), so a method is compared with the
    # all-human baseline on exactly the same traffic.
    rng = np.random.default_rng([seed, demand_seed(context)])
    vtypes = make_vtypes(context)
    routes: list[str] = []
    arrivals: list[tuple[float, str, str, int]] = []  # (depart, route id, vehicle id stem, lane)
    for approach in context.inflow_approaches:  # a single-approach task: the other approaches stay empty
        chain = topology.approach_edges.get(approach.name)
        if chain is None:
            raise ValueError(f"ScenarioContext {context.name!r}: the network has no approach edge {approach.name}2TL")
        # IntersectionZoo's demand lanes: those of X2TL, without the lane a turn bay adds at the stop line
        lanes = tuple(range(topology.approach_lanes.get(approach.name, approach.lanes)))
        feeders = topology.feeders.get(approach.name, {})
        shares = {f: FEEDER_SHARES[f] for f in FEEDER_SHARES if f in feeders}
        feeder_edges: dict[str, str | None] = {f: feeders[f][0] for f in shares}
        if not shares:  # unusual dataset net: depart on the approach itself
            feeder_edges, shares = {"0": None}, {"0": 1.0}
        total = sum(shares.values())
        for letter, feeder in feeder_edges.items():
            for target, exit_share in context.exit_shares(approach.name).items():
                exit_edge = topology.exit_edges.get(target)
                if exit_edge is None:
                    raise ValueError(f"ScenarioContext {context.name!r}: the network has no exit edge TL2{target}")
                route_id = f"{approach.name}{letter}_{target}"
                edges = ([feeder] if feeder else []) + list(chain) + [exit_edge]
                routes.append(f'    <route id="{route_id}" edges="{" ".join(edges)}"/>')
                # veh/s of each (route, depart lane) process
                rate = approach.demand / 3600.0 * shares[letter] / total * exit_share
                for lane in lanes:
                    if rate <= 0:
                        continue
                    # Poisson process: draw enough exponential gaps at once, keep those before the horizon
                    expected = rate * horizon
                    n_draw = int(expected + 6 * math.sqrt(expected) + 10)
                    times = np.cumsum(rng.exponential(1.0 / rate, size=n_draw))
                    while times[-1] < horizon:  # practically never
                        times = np.concatenate([times, times[-1] + np.cumsum(rng.exponential(1.0 / rate, n_draw))])
                    for k, t in enumerate(times[times < horizon]):
                        arrivals.append((float(t), route_id, f"{route_id}_{lane}.{k}", lane))
    arrivals.sort(key=lambda a: (a[0], a[2]))
    # vehicle categories: mix entry, electric, AV, driver (all drawn for every trip: common random numbers)
    mix = context.vehicle_mix
    weights = np.array([e.share for e in mix])
    n = len(arrivals)
    entry_idx = rng.choice(len(mix), size=n, p=weights / weights.sum())
    electric = rng.random(n) < context.electric_share
    is_av = rng.random(n) < context.penetration
    driver = rng.integers(0, HUMAN_DRIVERS, size=n)
    izoo = context.drivers == "intersectionzoo"
    row_u = rng.random(n) if izoo else np.zeros(n)  # IntersectionZoo: one table row per trip
    lines = [
        '<?xml version="1.0" encoding="UTF-8"?>',
        f"<!-- mrmel-sb3 scenario {context.name} seed {seed} -->",
        "<routes>",
    ]
    vehicles: list[str] = []
    for i, (t, route_id, vid, lane) in enumerate(arrivals):
        entry = mix[entry_idx[i]]
        fuel = "electric" if electric[i] else entry.fuel
        stem = _stem(entry.vehicle_class, entry.moves_type, fuel, entry.age)
        if is_av[i]:
            vtype = f"av_{stem}"
        elif izoo:
            vtype = f"human_{vid}"
            moves_type = entry.moves_type or _MOVES_OF_CLASS[entry.vehicle_class]
            table = idm_table(IDM_TABLE[moves_type])
            row = table[min(int(row_u[i] * len(table)), len(table) - 1)]
            av = vtypes[f"av_{stem}"]
            vtypes[vtype] = VTypeInfo(
                is_av=False,
                vehicle_class=av.vehicle_class,
                fuel=av.fuel,
                age=av.age,
                emission_class=av.emission_class,
                electric=av.electric,
                moves_type=av.moves_type,
                length=LENGTHS[moves_type],
                **{key: round(float(v), 4) for key, v in zip(IDM_COLUMNS, row)},
            )
        else:
            vtype = f"human_{stem}_{driver[i]}"
        vehicles.append(
            f'    <vehicle id="{vid}" type="{vtype}" route="{route_id}" depart="{t:.2f}" '
            f'departLane="{lane}" departSpeed="{DEPART_SPEED:g}"/>'
        )
    lines += [_vtype_xml(vid, info, izoo) for vid, info in vtypes.items()]
    lines += routes
    lines += vehicles
    lines.append("</routes>\n")
    return "\n".join(lines), vtypes


def build_scenario(
    context: ScenarioContext, seed: int, horizon: float = 1000.0, cache_dir: str | os.PathLike[str] | None = None
) -> BuiltScenario:
    """Network and demand files of a scenario, built or taken from the cache.

    The network is cached by :func:`network_key` (geometry and signal plan only), the routes by the
    context's content hash, the seed and the horizon.

    :param context: the scenario context (generated, or imported from IntersectionZoo: its net is used as-is)
    :param seed: demand seed (>= 0)
    :param horizon: vehicles depart in ``[0, horizon)`` (s)
    :param cache_dir: cache directory (default ``$MRMEL_SB3_CACHE`` or ``~/.cache/mrmel-sb3``)
    :return: the built scenario
    """
    if not isinstance(context, ScenarioContext):
        raise ValueError(f"build_scenario: context must be a ScenarioContext, got {type(context).__name__}")
    if not isinstance(seed, int | np.integer) or isinstance(seed, bool) or seed < 0:
        raise ValueError(f"build_scenario: seed={seed!r} is invalid; must be an integer >= 0")
    if not isinstance(horizon, int | float) or not 0 < horizon <= 1e6:
        raise ValueError(f"build_scenario: horizon={horizon!r} is invalid; must be in (0, 1e6] s")
    seed, horizon = int(seed), float(horizon)
    root = _resolve_cache(cache_dir)
    net_file = build_network(context, root)
    topology = read_topology(net_file)
    route_dir = root / "routes"
    route_dir.mkdir(parents=True, exist_ok=True)
    route_file = route_dir / f"{_route_key(context, seed, horizon)}.rou.xml"
    # made again on a cache hit too (a few ms): the per-trip vTypes of IntersectionZoo's drivers come with it
    text, vtypes = _routes_xml(context, topology, seed, horizon)
    if not route_file.is_file():
        _atomic_write(route_file, text)
    return BuiltScenario(
        context=context,
        net_file=net_file,
        route_file=route_file,
        additional_files=(),
        vtypes=vtypes,
        seed=seed,
        horizon=horizon,
        approach_edges=dict(topology.approach_edges),
        exit_edges=dict(topology.exit_edges),
    )
