"""Named layout of the per-vehicle eco-driving observation.

Every AV slot of :class:`~mrmel_sb3.ecodriving.vec_env.EcoDrivingVecEnv` observes one flat float32
vector. :class:`ObservationLayout` names its entries, knows where each field sits and how it was
normalised, so that experts (IDM, GLOSA) and users read fields by name and recover physical values:

.. code-block:: python

    layout = ObservationLayout()
    speed = layout.raw(obs, "speed")          # m/s, shape (n_envs,)
    d = layout.raw(obs, "stop_line_distance")  # m, signed

Default fields (``value = physical / scale``; one-hots and flags have scale 1):

======================  =====  ==========  =============================================================
field                   size   scale       meaning
======================  =====  ==========  =============================================================
speed                   1      15 m/s      ego speed
stop_line_distance      1      250 m       signed distance to the stop line of the central signal
                                           (> 0 before it, < 0 after it; clipped to ±2 scales)
phase                   3      1           own signal class one-hot: green, yellow, red
time_to_switch          1      100 s       time until the own signal class changes (static program)
time_to_green           1      100 s       time until the own signal is next green (0 while green)
edge                    3      1           edge class one-hot: incoming, in junction, outgoing
lane_index              1      4 lanes     lane index (0 = rightmost)
destination             3      1           turn at the signal one-hot: right, straight, left
<n>_speed, <n>_gap      1+1    15, 250     neighbour n in leader, follower, left_leader,
                                           left_follower, right_leader, right_follower: speed (m/s)
                                           and bumper-to-bumper gap (m); missing → speed 0, gap 250 m
penetration             1      1           AV penetration rate of the scenario
green_time, red_time    1+1    100 s       green and red durations of the own approach
cycle                   1      100 s       signal cycle
speed_limit             1      15 m/s      speed limit of the own approach
lane_length             1      250 m       length of the own approach
grade                   1      0.1         road grade of the own approach (rise / run)
temperature             1      50 °C       air temperature
humidity                1      100 %       relative humidity
electric                1      1           1 for a battery-electric vehicle
vehicle_class           k      1           one-hot over ``vehicle_classes`` (unknown → all 0)
fuel                    m      1           one-hot over ``fuels`` (unknown → all 0)
age                     1      20 years    vehicle age
active                  1      1           1 when the slot holds a vehicle, 0 for an empty slot
======================  =====  ==========  =============================================================

Empty slots observe all zeros (so ``active == 0``).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from gymnasium import spaces

#: Default normalisation scales (physical unit per observation unit).
SPEED_SCALE = 15.0
DISTANCE_SCALE = 250.0
TIME_SCALE = 100.0
LANE_SCALE = 4.0
GRADE_SCALE = 0.1
TEMPERATURE_SCALE = 50.0
HUMIDITY_SCALE = 100.0
AGE_SCALE = 20.0

#: Gap reported for a missing neighbour, and the search distance for neighbours (m).
FAR_GAP = 250.0

NEIGHBOURS: tuple[str, ...] = (
    "leader",
    "follower",
    "left_leader",
    "left_follower",
    "right_leader",
    "right_follower",
)
PHASE_CLASSES: tuple[str, ...] = ("green", "yellow", "red")
EDGE_CLASSES: tuple[str, ...] = ("incoming", "junction", "outgoing")
DESTINATIONS: tuple[str, ...] = ("right", "straight", "left")
DEFAULT_VEHICLE_CLASSES: tuple[str, ...] = ("passenger", "delivery", "truck", "bus")
DEFAULT_FUELS: tuple[str, ...] = ("gasoline", "diesel", "electric")


class ObservationLayout:
    """Names, positions and normalisation scales of the per-vehicle observation.

    :param vehicle_classes: vocabulary of the ``vehicle_class`` one-hot
    :param fuels: vocabulary of the ``fuel`` one-hot
    :param speed_scale: m/s per unit for speeds
    :param distance_scale: m per unit for distances and gaps
    :param time_scale: s per unit for signal times
    """

    def __init__(
        self,
        vehicle_classes: Sequence[str] = DEFAULT_VEHICLE_CLASSES,
        fuels: Sequence[str] = DEFAULT_FUELS,
        speed_scale: float = SPEED_SCALE,
        distance_scale: float = DISTANCE_SCALE,
        time_scale: float = TIME_SCALE,
    ) -> None:
        for label, value in (("speed_scale", speed_scale), ("distance_scale", distance_scale)):
            if not value > 0:
                raise ValueError(f"ObservationLayout: {label}={value} is invalid; must be > 0")
        if not time_scale > 0:
            raise ValueError(f"ObservationLayout: time_scale={time_scale} is invalid; must be > 0")
        for label, vocab in (("vehicle_classes", vehicle_classes), ("fuels", fuels)):
            if len(vocab) == 0 or len(set(vocab)) != len(vocab):
                raise ValueError(
                    f"ObservationLayout: {label}={tuple(vocab)!r} is invalid; must be non-empty and unique"
                )
        self.vehicle_classes = tuple(str(v) for v in vehicle_classes)
        self.fuels = tuple(str(f) for f in fuels)
        self.speed_scale = float(speed_scale)
        self.distance_scale = float(distance_scale)
        self.time_scale = float(time_scale)

        fields: list[tuple[str, int, float]] = [
            ("speed", 1, self.speed_scale),
            ("stop_line_distance", 1, self.distance_scale),
            ("phase", len(PHASE_CLASSES), 1.0),
            ("time_to_switch", 1, self.time_scale),
            ("time_to_green", 1, self.time_scale),
            ("edge", len(EDGE_CLASSES), 1.0),
            ("lane_index", 1, LANE_SCALE),
            ("destination", len(DESTINATIONS), 1.0),
        ]
        for n in NEIGHBOURS:
            fields += [(f"{n}_speed", 1, self.speed_scale), (f"{n}_gap", 1, self.distance_scale)]
        fields += [
            ("penetration", 1, 1.0),
            ("green_time", 1, self.time_scale),
            ("red_time", 1, self.time_scale),
            ("cycle", 1, self.time_scale),
            ("speed_limit", 1, self.speed_scale),
            ("lane_length", 1, self.distance_scale),
            ("grade", 1, GRADE_SCALE),
            ("temperature", 1, TEMPERATURE_SCALE),
            ("humidity", 1, HUMIDITY_SCALE),
            ("electric", 1, 1.0),
            ("vehicle_class", len(self.vehicle_classes), 1.0),
            ("fuel", len(self.fuels), 1.0),
            ("age", 1, AGE_SCALE),
            ("active", 1, 1.0),
        ]
        self._slices: dict[str, slice] = {}
        self._scales: dict[str, float] = {}
        start = 0
        for name, size, scale in fields:
            self._slices[name] = slice(start, start + size)
            self._scales[name] = scale
            start += size
        self.size = start
        self.names: tuple[str, ...] = tuple(name for name, _, _ in fields)

    # -- lookup -----------------------------------------------------------------------------------
    def _check(self, name: str) -> None:
        if name not in self._slices:
            raise ValueError(f"ObservationLayout: unknown field {name!r}; known fields: {', '.join(self.names)}")

    def slice(self, name: str) -> slice:
        """Position of a field in the observation vector.

        :param name: field name
        """
        self._check(name)
        return self._slices[name]

    def index(self, name: str) -> int:
        """First index of a field (the index itself for a one-entry field).

        :param name: field name
        """
        return self.slice(name).start

    def width(self, name: str) -> int:
        """Number of entries of a field.

        :param name: field name
        """
        s = self.slice(name)
        return s.stop - s.start

    def scale(self, name: str) -> float:
        """Physical units per observation unit of a field (1 for one-hots and flags).

        :param name: field name
        """
        self._check(name)
        return self._scales[name]

    def raw(self, obs: np.ndarray, name: str) -> np.ndarray:
        """Physical value of a field from a batch of observations.

        :param obs: observations, shape ``(n, size)`` or ``(size,)``
        :param name: field name
        :return: shape ``(n,)`` for one-entry fields, ``(n, width)`` otherwise (batch dim dropped for 1-d input)
        """
        obs = np.asarray(obs)
        if obs.shape[-1] != self.size:
            raise ValueError(f"ObservationLayout.raw: obs has {obs.shape[-1]} entries; this layout has {self.size}")
        s = self.slice(name)
        values = obs[..., s].astype(np.float64) * self._scales[name]
        return values[..., 0] if s.stop - s.start == 1 else values

    # -- spaces -----------------------------------------------------------------------------------
    def observation_space(self) -> spaces.Box:
        """The Box matching this layout (unbounded float32: normalised values are O(1), not clipped)."""
        return spaces.Box(low=-np.inf, high=np.inf, shape=(self.size,), dtype=np.float32)

    def check_space(self, space: spaces.Space, who: str = "expert") -> None:
        """Raise ``ValueError`` unless ``space`` is a flat Box of exactly this layout's size.

        :param space: the space to check
        :param who: name used in the message
        """
        if not isinstance(space, spaces.Box) or space.shape != (self.size,):
            raise ValueError(
                f"{who} cannot read observation space {space}; needs a flat Box of shape ({self.size},) "
                "from the eco-driving ObservationLayout"
            )

    def empty(self, n: int) -> np.ndarray:
        """Observations of ``n`` empty slots (all zeros, ``active = 0``).

        :param n: number of slots
        """
        return np.zeros((n, self.size), dtype=np.float32)

    def __eq__(self, other: object) -> bool:
        return (
            isinstance(other, ObservationLayout)
            and self.names == other.names
            and self.vehicle_classes == other.vehicle_classes
            and self.fuels == other.fuels
            and self._scales == other._scales
        )

    def __hash__(self) -> int:
        return hash((self.names, self.vehicle_classes, self.fuels))

    def __repr__(self) -> str:
        return f"ObservationLayout(size={self.size}, vehicle_classes={self.vehicle_classes}, fuels={self.fuels})"

    def describe(self) -> str:
        """A table of ``name  slice  scale`` lines, for logs and docs."""
        rows = [
            f"{n:22s} [{self._slices[n].start:3d}:{self._slices[n].stop:3d}]  x{self._scales[n]:g}" for n in self.names
        ]
        return "\n".join(rows)
