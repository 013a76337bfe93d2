"""One SUMO simulation of a signalised intersection whose AVs occupy a fixed number of slots.

:class:`SlotSimulation` owns one libsumo simulation (libsumo runs one simulation per process, so the
vectorised env hosts each one in its own worker process). It maps the AVs that are in the network to
``n_slots`` slots, applies one longitudinal acceleration per slot, and returns per-slot observations
(:mod:`~mrmel_sb3.ecodriving.observation`), rewards (:mod:`~mrmel_sb3.ecodriving.reward`), ``done``
flags and infos with the slot semantics of :class:`~mrmel_sb3.ecodriving.vec_env.EcoDrivingVecEnv`.

Episode (one "sim episode" = one scenario run):

- a scenario context is drawn (seeded RNG of the simulation), built into SUMO files
  (:func:`~mrmel_sb3.ecodriving.builder.build_scenario`, seed drawn per episode) and started with
  ``--step-length 0.5 --time-to-teleport -1 --collision.check-junctions --collision.action warn
  --seed <episode seed>`` (IntersectionZoo's options, with ``warn`` for its ``none``: the same dynamics, but
  SUMO registers the collisions so that they are counted);
- warm-up (default 25 s = 50 steps): SUMO drives everyone; vehicles in the control region during the
  warm-up or the step after it are excluded from the metrics (IntersectionZoo's 50 + 1 steps);
- then every step: each AV in a slot gets ``setSpeed``-like control, a *near-instant slow-down*
  ``slowDown(v_target, 1 ms)`` with ``v_target = clip(v + a·dt, 0, lane speed limit)``: SUMO applies
  it for the next step only, and its safe speed (leader, signal) stays in force (speed mode 25: safe
  speed, right of way, red-light braking; no vType accel/decel caps). The
  lane-change guard of IntersectionZoo skips the action when SUMO is visibly slowing the car for a lane
  change (``|v_sumo − v_idm| ≥ 0.5`` and ``|v_sumo − v| ≥ 0.5``, with ``v_sumo`` SUMO's own speed
  without TraCI and ``v_idm`` the speed an IDM driver would have reached);
- AVs are controlled in IntersectionZoo's control region — the incoming approach, the junction and the
  exit; on the feeders SUMO drives them. An AV that enters the region takes the lowest free slot
  (:mod:`~mrmel_sb3.ecodriving.slots`); while no slot is free SUMO drives it (its vType's IDM) and the
  AV-step counts in :attr:`EpisodeMetrics.uncontrolled_av_share`;
- the episode ends at the horizon (default 1000 s including the warm-up) or at a gridlock (as
  IntersectionZoo: more than 150 AVs in the control region and a mean speed there below 0.5 m/s; an
  all-human episode never ends early): active slots are truncated, the metrics of the episode are handed
  out, a new scenario is drawn and started.

Action bounds: accelerations in ``[-3, 3]`` m/s² (:data:`ACTION_LOW`, :data:`ACTION_HIGH`), a
comfortable envelope containing the paper's ±0.1 constant experts and IDM/GLOSA outputs; SUMO's own
vType limits do not cut them (speed mode 25); SUMO's safe speed may.

One concept per module: the network tables (:mod:`~mrmel_sb3.ecodriving.network`), the vehicle state
table and its sentinel checks (:mod:`~mrmel_sb3.ecodriving.vehicles`), slot allocation
(:mod:`~mrmel_sb3.ecodriving.slots`), the neighbour search (:mod:`~mrmel_sb3.ecodriving.neighbours`), the
reward (:mod:`~mrmel_sb3.ecodriving.reward`) and metrics (:mod:`~mrmel_sb3.ecodriving.metrics`); this module
runs SUMO and puts them together.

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
import copy
import math
import operator
import os
import time
import weakref
from collections.abc import Callable, Sequence
from itertools import repeat
from typing import Any

import numpy as np

from mrmel_sb3.ecodriving.builder import build_scenario
from mrmel_sb3.ecodriving.emissions import (
    EMISSION_MODEL_NAMES,
    EmissionInputs,
    EmissionModel,
    FunctionEmissionModel,
    SumoEmissionModel,
)
from mrmel_sb3.ecodriving.experts import MAX_ACCEL, MIN_ACCEL, IDMExpert, _clip
from mrmel_sb3.ecodriving.metrics import EpisodeMetrics, MetricsRecorder, StepProgress
from mrmel_sb3.ecodriving.neighbours import find_neighbours
from mrmel_sb3.ecodriving.network import NetTables, build_tables
from mrmel_sb3.ecodriving.neuralmoves import NeuralMOVESEmissionModel
from mrmel_sb3.ecodriving.observation import DESTINATIONS, FAR_GAP, NEIGHBOURS, ObservationLayout
from mrmel_sb3.ecodriving.reward import RewardConfig, individual_reward, share_rewards, share_rewards_by_lane
from mrmel_sb3.ecodriving.slots import SlotAllocator
from mrmel_sb3.ecodriving.sumo_home import ensure_sumo_home, sumo_binary
from mrmel_sb3.ecodriving.vehicles import (
    MAX_SPEED,
    VAR_LEADER,
    VAR_SPEED_WITHOUT_TRACI,
    VehicleState,
    VehicleTable,
)
from mrmel_sb3.experts import is_hand_over

#: Action bounds (m/s²).
ACTION_LOW = MIN_ACCEL
ACTION_HIGH = MAX_ACCEL
#: Gridlock: more than this many AVs in the control region ...
GRIDLOCK_VEHICLES = 150
#: ... with a mean speed there below this (m/s) ends the episode.
GRIDLOCK_SPEED = 0.5
#: Duration of the near-instant slow-down (s).
SLOWDOWN_DURATION = 1e-3
#: Lane-change guard threshold (m/s).
GUARD_THRESHOLD = 0.5
#: The SlotSimulation that holds this process's libsumo simulation (libsumo has one per process).
_LIBSUMO_OWNER: weakref.ref[SlotSimulation] | None = None
#: SUMO speed mode of controlled AVs: safe speed (1) + right of way (8) + brake hard at red (16).
AV_SPEED_MODE = 25
#: SUMO ``--collision.action`` values.
COLLISION_ACTIONS = ("none", "warn", "teleport", "remove")
TL_CURRENT_PHASE = 0x28
TL_NEXT_SWITCH = 0x2D
_GET_LEADER = operator.itemgetter(VAR_LEADER)
_GET_SPEED_WO = operator.itemgetter(VAR_SPEED_WITHOUT_TRACI)


def _sumo_module(gui: bool) -> Any:

    ensure_sumo_home()
    if gui:
        import traci

        return traci
    import libsumo

    return libsumo


def invalid_actions(values: np.ndarray, handover: bool) -> tuple[np.ndarray, str]:
    """Indices of the actions a simulation refuses, and what it allows, for its one-line error.

    :param values: one acceleration per slot
    :param handover: :data:`~mrmel_sb3.experts.HAND_OVER` (NaN) hands the AV over to SUMO for the step
        (inf is refused all the same)
    """
    refused = ~np.isfinite(values) & ~is_hand_over(values) if handover else ~np.isfinite(values)
    return np.flatnonzero(refused), ("finite, or NaN to hand the step over to SUMO" if handover else "finite")


def make_emission_model(model: EmissionModel | Callable[[EmissionInputs], np.ndarray] | str | None) -> EmissionModel:
    """Resolve the ``emission_model`` argument of the env.

    :param model: ``None`` or ``"neuralmoves"`` for the MOVES surrogates (the default), ``"sumo"`` for SUMO's
        model, an :class:`EmissionModel`, or a function
    """
    if isinstance(model, str) and model == "sumo":
        return SumoEmissionModel()
    if model is None or (isinstance(model, str) and model == "neuralmoves"):
        return NeuralMOVESEmissionModel()
    if isinstance(model, EmissionModel):
        return model
    if callable(model):
        return FunctionEmissionModel(model)
    raise ValueError(
        f"emission_model={model!r} is invalid; allowed: {list(EMISSION_MODEL_NAMES)}, an EmissionModel or a function"
    )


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
    :param emission_model: ``"neuralmoves"``/``None`` (NeuralMOVES, the default), ``"sumo"`` (HBEFA4), an
        :class:`EmissionModel` or a function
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
    :param collision_action: SUMO's ``--collision.action``. ``"warn"`` (the default) takes no action on the
        vehicles, like IntersectionZoo's ``"none"``, but SUMO still detects and registers the collisions, so
        they are counted (with ``"none"`` SUMO skips the detection and every count reads 0, measured);
        ``"teleport"`` (SUMO's default: libsumo then returns sentinel values for the teleported vehicles,
        which are caught and counted) or ``"remove"``
    :param handover: accept :data:`~mrmel_sb3.experts.HAND_OVER` (NaN) actions: it leaves that slot's AV to
        SUMO's own driver for the step
        (what an expert with ``hands_over = True`` asks for, see :func:`mrmel_sb3.experts.hands_over`);
        ``False``: NaN is refused like any non-finite action
    """

    #: read libsumo state with per-vehicle getters (``False``: subscriptions, as through TraCI; same values)
    _use_getters = True
    # static features per (route, vehicle kind) of the current tables, set lazily by _static_features
    _static_cache: tuple[NetTables, dict[tuple, np.ndarray]]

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
        collision_action: str = "warn",
        handover: bool = False,
    ) -> None:
        if not isinstance(n_slots, int | np.integer) or n_slots < 1:
            raise ValueError(f"SlotSimulation: n_slots={n_slots!r} is invalid; must be an integer >= 1")
        if not (isinstance(step_length, int | float) and 0 < step_length <= 5):
            raise ValueError(f"SlotSimulation: step_length={step_length!r} is invalid; must be in (0, 5] s")
        if not (isinstance(warmup, int | float) and warmup >= 0):
            raise ValueError(f"SlotSimulation: warmup={warmup!r} is invalid; must be >= 0 s")
        if not (isinstance(horizon, int | float) and horizon > warmup + step_length):
            raise ValueError(
                f"SlotSimulation: horizon={horizon!r} is invalid; must exceed warmup + one step "
                f"({warmup + step_length} s)"
            )
        if collision_action not in COLLISION_ACTIONS:
            raise ValueError(
                f"SlotSimulation: collision_action={collision_action!r} is invalid; allowed "
                f"{', '.join(COLLISION_ACTIONS)}"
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
        self.collision_action = collision_action
        self.handover = bool(handover)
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
        key: Any  # ("fixed", name), an index into a sequence, or a name (see _key_of)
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
        self._assign_slots()
        self._read_slots()
        self._starting = False

    def _sumo_cmd(self, seed: int) -> list[str]:
        binary = "sumo-gui" if self.gui else "sumo"
        if self.gui:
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
            "--collision.action",
            self.collision_action,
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
        self.tables = build_tables(sumo, tl_id, self.context)
        sumo.trafficlight.subscribe(tl_id, [TL_CURRENT_PHASE, TL_NEXT_SWITCH])
        self.vehicles = VehicleTable(
            sumo,
            self.tables,
            dict(self.built.vtypes),
            self.step_length,
            read_co2=self.emission_model.uses_sumo_co2,
            use_getters=self._use_getters,
        )
        self._native = self.vehicles.native
        self._av_vars = list(self.vehicles.base_vars) + ([VAR_LEADER] if self.sumo_leader else [])
        if self.lane_change_guard:
            self._av_vars.append(VAR_SPEED_WITHOUT_TRACI)
        self._av_params = {VAR_LEADER: FAR_GAP}
        self._fresh = np.zeros(self.n_slots, dtype=bool)  # slot got its vehicle after the last state read
        self.slots = SlotAllocator(self.n_slots)
        self._slot_static = np.zeros((self.n_slots, self.layout.size), dtype=np.float32)
        self._slot_return = np.zeros(self.n_slots)
        self._slot_len = np.zeros(self.n_slots, dtype=np.int64)
        self._obs = self.layout.empty(self.n_slots)
        self._occ = np.zeros(0, dtype=np.int64)
        self._empty_obs = self.layout.empty(1)[0]
        self._pred_idm = np.full(self.n_slots, np.nan)
        self._sumo_speed = np.full(self.n_slots, np.nan)
        self._slot_speed = np.zeros(self.n_slots)
        self._slot_lane = np.full(self.n_slots, -1, dtype=np.int64)
        self._warm = self.warmup > 0
        self._time = float(sumo.simulation.getTime())
        self._steps = 0
        self._arrived_rows: list[int] = []
        ctx = self.context
        self.metrics_recorder = MetricsRecorder(
            scenario=getattr(ctx, "name", "?"),
            seed=self.episode_seed,
            horizon=self.horizon,
            warmup=self.warmup,
            step_length=self.step_length,
            by_region=True,
        )
        # IntersectionZoo's vehicle set leaves out the vehicles in the control region during its 50 + 1
        # uncontrolled steps (its reset steps once, then the warm-up); our control starts after the warm-up
        self._metric_warm_steps = round(self.warmup / self.step_length) + 1
        self._reported_av_steps = (0, 0)  # the slots' AV-step counts already in a StepProgress
        self._temperature = float(getattr(ctx, "temperature", 20.0))
        self._humidity = float(getattr(ctx, "humidity", 50.0))
        self.state: VehicleState | None = None
        self._emission = np.zeros(0)
        self._in_region = np.zeros(0, dtype=bool)

    @property
    def _slot_row(self) -> np.ndarray:
        """Vehicle row of each slot (``-1``: empty)."""
        return self.slots.slot_row

    @property
    def _ids(self) -> list[str]:
        return self.vehicles.ids

    # -- slots ------------------------------------------------------------------------------------------
    def _assign_slots(self) -> None:
        """Free slots to the AVs in the control region that have none (departure order), and count AV-steps."""
        state, veh = self.state, self.vehicles
        if state is None or len(state) == 0:
            return
        rows, lanes = state.rows, state.lanes
        in_region = self.tables.lane_controlled[np.maximum(lanes, 0)] & (lanes >= 0)
        cand = rows[veh.is_av[rows] & in_region & (veh.slot[rows] < 0)]
        cand.sort()
        slots, new_rows = self.slots.assign(cand, veh.slot)
        if len(cand) > len(new_rows):
            left_out = cand[len(new_rows) :]
            fresh = left_out[~veh.ever_uncontrolled[left_out]]
            veh.ever_uncontrolled[fresh] = True
            self.metrics_recorder.n_av_uncontrolled += len(fresh)
        if len(new_rows) == 0:
            return
        sumo = self._sumo
        for slot, row in zip(slots.tolist(), new_rows.tolist()):
            vid = veh.ids[row]
            self._slot_static[slot] = self._static_features(row)
            self._slot_return[slot] = 0.0
            self._slot_len[slot] = 0
            self._pred_idm[slot] = np.nan
            if self._native is None:
                sumo.vehicle.subscribe(vid, self._av_vars, parameters=self._av_params)
            self._fresh[slot] = True
            # Keep SUMO's safe speed, right of way and red-light braking, but not the vType's accel / decel
            # caps: the policy's [-3, 3] m/s² must be realisable (a capped brake behind a stopped queue made
            # controlled AVs rear-end: measured 52 collisions in 300 s of GLOSA at 100 % with the human vType).
            sumo.vehicle.setSpeedMode(vid, AV_SPEED_MODE)
        self.metrics_recorder.n_av_controlled += len(new_rows)

    def _static_features(self, row: int) -> np.ndarray:
        # the same for every vehicle of one route and vehicle kind in an episode: cached per episode
        veh = self.vehicles
        key = (veh.route_of_row[row], veh.electric[row], veh.vclass[row], veh.fuel[row], veh.age[row])
        cache = self.__dict__.get("_static_cache")
        if cache is None or cache[0] is not self.tables:
            cache = self._static_cache = (self.tables, {})
        out = cache[1].get(key)
        if out is None:
            out = cache[1][key] = self._compute_static_features(row)
        return out

    def _compute_static_features(self, row: int) -> np.ndarray:
        lay = self.layout
        veh = self.vehicles
        out = np.zeros(lay.size, dtype=np.float32)
        ctx = self.context
        approach_name, exit_name, _ = veh.route_of_row[row]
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
        put("electric", float(veh.electric[row]))
        if veh.vclass[row] in lay.vehicle_classes:
            out[lay.index("vehicle_class") + lay.vehicle_classes.index(veh.vclass[row])] = 1.0
        if veh.fuel[row] in lay.fuels:
            out[lay.index("fuel") + lay.fuels.index(veh.fuel[row])] = 1.0
        put("age", float(veh.age[row]))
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
        colliding = sumo.simulation.getCollidingVehiclesNumber()
        if colliding:  # getCollidingVehiclesNumber counts vehicles: two per collision
            rec.colliding_vehicles += colliding
            rec.collisions += len(sumo.simulation.getCollisions())
        rec.teleports += sumo.simulation.getStartingTeleportNumber()
        veh = self.vehicles
        self._arrived_rows = []
        for vid in sumo.simulation.getArrivedIDList():
            row = veh.remove(vid)
            if row is not None:
                self._arrived_rows.append(row)
                rec.on_arrived(row, self._time)
        for vid in sumo.simulation.getDepartedIDList():
            row = veh.add(vid)
            rec.on_departed(row, self._time, warm=self._warm, is_av=bool(veh.is_av[row]))
        if self._warm and self._time >= self.warmup - 1e-9:
            rec.warmup_end = self._time
        self._fresh[:] = False
        state = self.state = veh.read()
        rec.sentinel_readings += state.n_sentinels
        self._emission = self._emissions(state)
        lanes = state.lanes
        on_approach = self.tables.lane_on_approach[np.maximum(lanes, 0)] & (lanes >= 0)
        self._in_region = self.tables.lane_controlled[np.maximum(lanes, 0)] & (lanes >= 0)
        warm = self.warmup > 0 and self._steps <= self._metric_warm_steps
        rec.on_step(state.rows, state.speed, self._emission, on_approach, warm=warm, in_region=self._in_region)

    def _emissions(self, state: VehicleState) -> np.ndarray:
        """CO2 (g) of every vehicle in the network during the last step."""
        n = len(state)
        veh = self.vehicles
        rows = state.rows
        model = self.emission_model
        if type(model) is SumoEmissionModel:  # fast path of the default model (same result)
            assert state.sumo_co2 is not None  # SumoEmissionModel.uses_sumo_co2: read every step
            emission = state.sumo_co2 * (self.step_length / 1000.0)
            emission[veh.electric[rows]] = 0.0
            return emission
        if n == 0:
            return np.zeros(0)
        inputs = EmissionInputs(
            speed=state.speed,
            acceleration=state.accel,
            grade=self.tables.lane_grade[np.maximum(state.lanes, 0)],
            temperature=np.full(n, self._temperature),
            humidity=np.full(n, self._humidity),
            electric=veh.electric[rows],
            vehicle_class=veh.vclass[rows],
            fuel=veh.fuel[rows],
            age=veh.age[rows],
            emission_class=veh.emclass[rows],
            step_length=self.step_length,
            sumo_co2=state.sumo_co2,
            source_type=veh.moves_type[rows],
        )
        emission = np.asarray(model(inputs), dtype=np.float64)
        bad = ~np.isfinite(emission) | (emission < 0)
        if bad.any():  # a user model's NaN must not reach a reward or a metric
            self.metrics_recorder.sentinel_readings += int(bad.sum())
            emission = np.where(bad, 0.0, emission)
        return emission

    def _speed_limit(self, lanes: np.ndarray) -> np.ndarray:
        return np.where(lanes >= 0, self.tables.lane_speed[np.maximum(lanes, 0)], 0.0)

    def _read_slots(self) -> None:
        """Observations of the occupied slots from the current state (numpy)."""
        state = self.state
        lay = self.layout
        t = self.tables
        veh = self.vehicles
        obs = self._obs
        obs[:] = 0.0
        occ = self.slots.occupied()
        self._occ = occ
        if len(occ) == 0 or state is None:
            return
        slot_rows = self.slots.slot_row[occ]
        idx = state.idx_of_row[slot_rows]
        present = idx >= 0  # a slot vehicle is always present (arrivals were removed), but stay safe
        occ, idx, slot_rows = occ[present], idx[present], slot_rows[present]
        self._occ = occ
        speed = state.speed[idx]
        lanes = state.lanes[idx]
        safe = np.maximum(lanes, 0)
        pos = state.pos[idx]
        d = t.lane_offset[safe] - pos
        d = _clip(d, -2 * lay.distance_scale, 2 * lay.distance_scale)
        # signal
        tl = self._sumo.trafficlight.getSubscriptionResults(self.tl_id)
        phase = int(tl[TL_CURRENT_PHASE])
        remaining = max(float(tl[TL_NEXT_SWITCH]) - self._time, 0.0)
        exit_codes = veh.exit_code[slot_rows]
        lane_link = t.lane_link_arr[safe, exit_codes]
        link = np.where((lanes >= 0) & (lane_link >= 0), lane_link, veh.default_link[slot_rows])
        n_links = t.phase_class.shape[1]
        link = _clip(link, 0, max(n_links - 1, 0))
        cls = t.phase_class[phase, link] if n_links else np.zeros(len(occ), dtype=np.int64)
        t_switch = remaining + (t.same_rest[phase, link] if n_links else 0.0)
        t_green = np.where(cls == 0, 0.0, remaining + (t.green_rest[phase, link] if n_links else 0.0))
        # neighbours from all vehicles' lane positions (numpy); optionally SUMO's own leader
        native = self._native
        if native is None:
            vals = state.vals or []
            slot_vals = [vals[i] for i in idx.tolist()]
        else:
            slot_ids = [veh.ids[r] for r in slot_rows.tolist()]
        neigh = self._neighbours(idx, exit_codes)
        if self.sumo_leader:
            if native is None:
                leader = self._subscribed_leaders(slot_vals, slot_rows)
            else:
                get_leader = self._sumo.vehicle.getLeader
                leader = [get_leader(vid, FAR_GAP) or ("", -1.0) for vid in slot_ids]
            neigh["leader"] = self._sumo_leaders(leader, slot_rows, state.idx_of_row, state.speed)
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
                wo[~((wo >= 0) & (wo <= MAX_SPEED))] = math.nan  # a sentinel: no guard decision this step
                self._sumo_speed[occ] = wo
            else:
                try:
                    self._sumo_speed[occ] = list(map(_GET_SPEED_WO, slot_vals))
                except KeyError:
                    self._sumo_speed[occ] = [v.get(VAR_SPEED_WITHOUT_TRACI, math.nan) for v in slot_vals]

    def _neighbours(self, idx: np.ndarray, exit_codes: np.ndarray) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """Neighbours of the slot vehicles at ``idx`` of the current state (:func:`find_neighbours`)."""
        assert self.state is not None
        return find_neighbours(self.tables, self.state, self.vehicles.length, idx, exit_codes)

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

    def _subscribed_leaders(self, slot_vals: list, slot_rows: np.ndarray) -> list:
        """SUMO's leader of the slot vehicles from their ``VAR_LEADER`` subscription (TraCI)."""
        try:
            return list(map(_GET_LEADER, slot_vals))
        except KeyError:  # a vehicle that got its slot this step has no leader result yet: ask once
            get_leader = self._sumo.vehicle.getLeader
            ids = self.vehicles.ids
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
        row_of = self.vehicles.row_of
        lead_row = np.fromiter(map(row_of.get, lead_ids, repeat(-1)), dtype=np.int64, count=len(leader))
        lead_idx = np.where(lead_row >= 0, idx_of_row[np.maximum(lead_row, 0)], -1)
        has = lead_idx >= 0
        min_gap = self.vehicles.min_gap[slot_rows]
        gap = np.minimum(np.where(has, np.asarray(lead_dist) + min_gap, FAR_GAP), FAR_GAP)
        return gap, np.where(has, speeds[np.maximum(lead_idx, 0)], 0.0)

    def _apply_actions(self, actions: np.ndarray) -> None:
        occ = self._occ
        if len(occ) == 0:
            return
        raw = actions[occ, 0].astype(np.float64)
        a = _clip(raw, ACTION_LOW, ACTION_HIGH)
        v = self._slot_speed[occ]
        lanes = self._slot_lane[occ]
        limit = np.where(lanes >= 0, self.tables.lane_speed[np.maximum(lanes, 0)], np.inf)
        target = _clip(v + a * self.step_length, 0.0, limit)
        apply = ~is_hand_over(raw)  # handed over: SUMO's own driver acts (refused unless handover=True)
        if self.lane_change_guard:
            sumo_v = self._sumo_speed[occ]
            pred = self._pred_idm[occ]
            known = ~np.isnan(pred) & ~np.isnan(sumo_v)
            skip = apply & known & (np.abs(sumo_v - pred) >= GUARD_THRESHOLD) & (np.abs(sumo_v - v) >= GUARD_THRESHOLD)
            apply &= ~skip
            self.metrics_recorder.guard_skips += int(skip.sum())
            # what an IDM driver would reach by the next step
            self._pred_idm[occ] = v + self._idm.acceleration(self._obs[occ]) * self.step_length
        native = getattr(self._sumo, "_libsumo", None)  # skip libsumo's Python wrapper
        slow_down = getattr(native, "vehicle_slowDown", None) or self._sumo.vehicle.slowDown
        rows = self.slots.slot_row[occ][apply]
        vids = map(self.vehicles.ids.__getitem__, rows.tolist())
        for _ in map(slow_down, vids, target[apply].tolist(), repeat(SLOWDOWN_DURATION)):
            pass

    def check_actions(self, actions: np.ndarray, offset: int = 0, who: str = "SlotSimulation") -> np.ndarray:
        """Validate a ``(n_slots, 1)`` action batch; raise on inf (and on NaN without ``handover``), naming
        the first bad slot.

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
        bad, allowed = invalid_actions(arr[:, 0], self.handover)
        if len(bad):
            k = int(bad[0])
            raise ValueError(
                f"{who}: action for env {offset + k} (sim {self.sim_index}, slot {k}) is {arr[k, 0]}; actions must "
                f"be {allowed}"
            )
        return arr

    def _rewards(self, stay: np.ndarray, left: np.ndarray, last_speed: np.ndarray, last_lane: np.ndarray) -> np.ndarray:
        """Rewards of the slots whose vehicle stayed (``stay``) and of those whose vehicle left (``left``)."""
        cfg = self.reward_config
        state = self.state
        assert state is not None
        idx = state.idx_of_row[self.slots.slot_row[stay]]
        lanes_stay = state.lanes[idx]
        prev = state.speed - state.accel * self.step_length  # the speed one step earlier (stop events)
        everyone = None
        if cfg.fleet == "lane":  # every vehicle's own reward is needed for the lane means: the slots' are among them
            everyone = individual_reward(
                cfg, state.speed, self._emission, state.accel, self._speed_limit(state.lanes), prev
            )
            own_stay = everyone[idx]
        else:
            own_stay = individual_reward(
                cfg, state.speed[idx], self._emission[idx], state.accel[idx], self._speed_limit(lanes_stay), prev[idx]
            )
        # a leaving vehicle: its last speed on its last lane, no more emission or acceleration
        lanes_left = last_lane[left]
        zeros = np.zeros(len(left))
        own_left = individual_reward(cfg, last_speed[left], zeros, zeros, self._speed_limit(lanes_left))
        own = np.concatenate([own_stay, own_left])
        if everyone is None:
            shared, _ = share_rewards(cfg, own, self._rng)
            return shared
        # IntersectionZoo's fleet reward: the mean over the vehicle's lane, humans included
        return share_rewards_by_lane(
            cfg,
            own,
            np.concatenate([lanes_stay, lanes_left]),
            np.concatenate([everyone, own_left]),
            np.concatenate([state.lanes, lanes_left]),
            self._rng,
            n_draws=self.n_slots,
        )

    def step(self, actions: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[dict[str, Any]]]:
        """Apply one acceleration per slot and advance one step.

        :param actions: accelerations (m/s²), shape ``(n_slots, 1)``; empty slots are ignored;
            ``None`` leaves every AV to SUMO's own driver for this step
        :return: observations ``(n_slots, obs_dim)``, rewards, dones, infos (one dict per slot)
        """
        if self.finished:
            raise ValueError("SlotSimulation.step: the sim episode has ended and auto_restart=False; call reset()")
        prev_obs = self._obs.copy()
        prev_occ_rows = self.slots.slot_row.copy()
        last_speed = self._slot_speed.copy()
        last_lane = self._slot_lane.copy()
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
        slot_of_row = self.vehicles.slot
        for row in self._arrived_rows:
            slot = int(slot_of_row[row])
            if slot >= 0:
                left_slots.append(slot)
                self.slots.release(slot)
                slot_of_row[row] = -1
        stay = np.flatnonzero((prev_occ_rows >= 0) & (self.slots.slot_row >= 0))
        left = np.array(left_slots, dtype=np.int64)
        slots = np.concatenate([stay, left])
        shared = self._rewards(stay, left, last_speed, last_lane)
        rewards[slots] = shared
        self._slot_return[slots] += shared
        self._slot_len[slots] += 1
        wall = round(time.time() - self._wall_start, 6)
        for k in left_slots:
            dones[k] = True
            infos[k]["terminal_observation"] = prev_obs[k]
            infos[k]["episode"] = {"r": float(self._slot_return[k]), "l": int(self._slot_len[k]), "t": wall}
        # free slots go to the AVs waiting in the control region (new arrivals in it)
        self._assign_slots()
        self._read_slots()
        self._attach_progress(infos)
        # horizon or gridlock: truncate every active slot, restart. As IntersectionZoo, a gridlock counts the AVs
        # in the control region (its agents) and the mean speed of every vehicle there, so it never ends an
        # all-human episode
        state = self.state
        gridlock = False
        if state is not None and len(state):
            region = self._in_region
            n_agents = int((region & self.vehicles.is_av[state.rows]).sum())
            gridlock = n_agents > GRIDLOCK_VEHICLES and float(np.mean(state.speed[region])) < GRIDLOCK_SPEED
        if self._time >= self.horizon - 1e-9 or gridlock:
            active = np.flatnonzero(self.slots.slot_row >= 0)
            for k in active.tolist():
                if dones[k]:
                    # this slot's vehicle left in this very step and a new one took the slot: the leaving
                    # vehicle's transition is closed above (its own terminal observation); the new vehicle has
                    # not acted yet, so it has no transition to truncate
                    continue
                dones[k] = True
                infos[k]["terminal_observation"] = self._obs[k].copy()
                infos[k]["TimeLimit.truncated"] = True
                if self._slot_len[k] > 0:
                    infos[k]["episode"] = {"r": float(self._slot_return[k]), "l": int(self._slot_len[k]), "t": wall}
            metrics = self._finish_metrics(gridlock)
            self.last_metrics = metrics
            infos[0]["sim_episode"] = metrics
            self._attach_progress(infos, final=True)
            if self.auto_restart:
                self._start_episode()
            else:
                self.finished = True
        return self._obs.copy(), rewards.astype(np.float32), dones, infos

    def _attach_progress(self, infos: list[dict[str, Any]], final: bool = False) -> None:
        """Put the step's completed vehicles and the AV-steps since the last report in ``infos[0]["sim_progress"]``.

        Only at steps where a vehicle completed, and at the episode's end (the AV-steps not yet reported).

        :param infos: the step's infos
        :param final: the episode ends with this step
        """
        co2, travel_time, stops = self.metrics_recorder.pop_completed()
        if not co2 and not final:
            return
        counts = (self.slots.steps_controlled, self.slots.steps_uncontrolled)
        controlled, uncontrolled = (now - before for now, before in zip(counts, self._reported_av_steps))
        self._reported_av_steps = counts
        if co2 or controlled or uncontrolled:
            infos[0]["sim_progress"] = StepProgress(co2, travel_time, stops, controlled, uncontrolled)

    def _finish_metrics(self, gridlock: bool, final: bool = True) -> EpisodeMetrics:
        rec = self.metrics_recorder
        rec.av_steps_controlled = self.slots.steps_controlled
        rec.av_steps_uncontrolled = self.slots.steps_uncontrolled
        return rec.finish(self._time, gridlock=gridlock, final=final)

    # -- controller loop (evaluation) --------------------------------------------------------------------
    def observations(self) -> np.ndarray:
        """Current slot observations (a copy)."""
        return self._obs.copy()

    def slot_vehicle_ids(self) -> list[str | None]:
        """SUMO id of the vehicle in each slot (``None``: empty), as the last observations show them."""
        ids = self.vehicles.ids
        return [ids[r] if r >= 0 else None for r in self.slots.slot_row.tolist()]

    @property
    def time(self) -> float:
        """Current simulation time (s)."""
        return self._time

    def metrics(self) -> EpisodeMetrics | None:
        """Metrics of the last finished sim episode (``None`` before the first one ends)."""
        return self.last_metrics

    def current_metrics(self) -> EpisodeMetrics:
        """Metrics of the running sim episode so far."""
        return self._finish_metrics(gridlock=False, final=False)

    def __repr__(self) -> str:
        return (
            f"SlotSimulation(n_slots={self.n_slots}, horizon={self.horizon:g}, seed={self.seed}, "
            f"sim_index={self.sim_index})"
        )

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

    def start_next_episode(self) -> np.ndarray:
        """Start the next episode after the last one :attr:`finished` (what ``auto_restart=True`` does by itself).

        :return: slot observations of the new episode
        """
        self._start_episode()
        return self._obs.copy()

    def abandon_episode(self) -> None:
        """After a fault: close SUMO and forget the episode being started or run, so the next command
        (``restart_episode``, ``reset``) starts afresh."""
        self.close()
        self._starting = False
        self.finished = False

    def peek_next_scenario(self) -> tuple[Any, str | None]:
        """The scenario the next episode start will draw, as ``(scenario_key, scenario_name)``.

        Drawn on a copy of the sampler RNG: nothing is consumed, and ``scenario_key`` / ``scenario_name``
        keep describing the current episode.
        """
        saved_rng, current = self._sampler_rng, (self.scenario_key, self.scenario_name)
        self._sampler_rng = copy.deepcopy(saved_rng)
        try:
            self._draw_scenario()
            return self.scenario_key, self.scenario_name
        finally:
            self._sampler_rng = saved_rng
            self.scenario_key, self.scenario_name = current

    @property
    def starting(self) -> bool:
        """Whether an episode start (scenario build, SUMO launch, warm-up) is under way: an error raised
        then is a failure to load the scenario."""
        return self._starting

    @property
    def episode_count(self) -> int:
        """Episodes started so far (each start launches SUMO)."""
        return self._episode

    @property
    def empty_observation(self) -> np.ndarray:
        """The observation of an empty slot (zeros; one shared array, the ``terminal_observation`` of every
        empty slot of a step)."""
        return self._empty_obs


DESTINATION_NAMES = DESTINATIONS
