"""The many-vehicle eco-driving env: an SB3 ``VecEnv`` whose envs are AV slots of SUMO simulations.

``num_envs = n_sims × slots_per_sim``. Each simulation
(:class:`~mrmel_sb3.ecodriving.simulation.SlotSimulation`) runs in its own worker process (libsumo holds
one simulation per process), talking through pipes like SB3's ``SubprocVecEnv``; env ``i`` is slot
``i % slots_per_sim`` of simulation ``i // slots_per_sim``. One shared policy drives every AV.

Slot semantics (what SB3 sees for env ``i``):

- an **empty** slot observes zeros (``active = 0``), gets reward 0 and ``done = True`` every step (a
  one-step dummy episode, so nothing leaks between vehicles); the rollout buffer of the core plugin
  drops these samples (``active`` flag);
- a **new AV** takes the lowest free slot when it departs; its first observation is returned on the
  step where the previous (dummy or real) episode of the slot closes;
- an **AV leaving** the network: ``done = True``, ``infos[i]["terminal_observation"]`` = its last
  observation, ``infos[i]["episode"] = {"r", "l", "t"}`` (return, length, wall time) — only for real
  AVs, so no ``VecMonitor`` is needed (it would count the dummy episodes);
- the **horizon** (or a gridlock) ends the sim episode: every active slot is done with
  ``infos[i]["TimeLimit.truncated"] = True`` (SB3 bootstraps from ``terminal_observation``), the
  simulation draws a new scenario from its own seeded RNG and restarts; the first slot of that
  simulation carries ``infos[i]["sim_episode"]``, an :class:`~mrmel_sb3.ecodriving.metrics.EpisodeMetrics`
  (also collected in :attr:`EcoDrivingVecEnv.episode_metrics`);
- every **vehicle completing its trip** goes to :attr:`EcoDrivingVecEnv.completed_vehicles` (its CO2,
  travel time and stops) and the AV-steps in the control region to :attr:`EcoDrivingVecEnv.av_steps`, so
  that training logs traffic metrics before the first sim episode ends (``SimMetricsCallback``);
- more AVs than slots: the extra AVs are driven by SUMO's own model for their whole trip and counted
  in ``EpisodeMetrics.n_av_uncontrolled``.

Actions: one longitudinal acceleration per slot, ``Box(-3, 3, (1,))`` m/s²; NaN or inf raises a
``ValueError`` naming the env index.

Faults (:mod:`~mrmel_sb3.ecodriving.faults`): a SUMO failure in one simulation — its worker process
dying (killed, SUMO crashing), libsumo raising ``TraCIException``/``FatalTraCIError`` in a step, a
scenario that cannot be built or loaded (e.g. a corrupt network) — does not stop training:

- it is warned about (``RuntimeWarning`` + the module logger) and appended to
  :attr:`EcoDrivingVecEnv.fault_log` as ``{"time", "sim", "scenario", "error"}``;
- every slot of that simulation is ``done`` on that step with ``infos[i]["mrmel_fault"]`` (the log
  entry) and ``terminal_observation`` (the slot's last observation); active slots also get
  ``TimeLimit.truncated = True``; rewards are 0 and no ``episode`` info is given for them;
- the simulation restarts on the *next* scenario of its sequence (a fresh SUMO; a new worker process,
  restored to the sampler state of its last episode start, if the old one died) and the step returns
  the new episode's first observations;
- a scenario failing ``max_scenario_failures`` times in a row (default 3; a finished episode of it
  resets the count) is excluded from sampling in every simulation, with a warning; if no scenario is
  left, :class:`~mrmel_sb3.ecodriving.faults.ScenarioFailure` is raised with a one-line message
  naming the scenario and its last error.

Resume: :meth:`EcoDrivingVecEnv.get_state` / :meth:`~EcoDrivingVecEnv.set_state` save and restore the
samplers (RNG states, episode counters, excluded scenarios, fault bookkeeping). The SUMO state of the
running episodes is *not* saved: after ``set_state`` the next ``reset`` starts, in each simulation, a
fresh episode on the scenario and episode seed the saved run would have drawn next.
"""

from __future__ import annotations

import collections
import contextlib
import copy
import logging
import multiprocessing as mp
import os
import signal
import time
import warnings
import weakref
from collections.abc import Callable, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvIndices, VecEnvStepReturn

from mrmel_sb3.ecodriving.emissions import EmissionInputs, EmissionModel
from mrmel_sb3.ecodriving.faults import ScenarioFailure
from mrmel_sb3.ecodriving.host import SimulationHost, serve, unpack
from mrmel_sb3.ecodriving.metrics import EpisodeMetrics, StepProgress
from mrmel_sb3.ecodriving.observation import ObservationLayout
from mrmel_sb3.ecodriving.ray_backend import BACKENDS, init_ray, spawn_actor
from mrmel_sb3.ecodriving.reward import RewardConfig
from mrmel_sb3.ecodriving.simulation import ACTION_HIGH, ACTION_LOW, SlotSimulation, invalid_actions

logger = logging.getLogger(__name__)
#: completed vehicles :attr:`EcoDrivingVecEnv.completed_vehicles` keeps (a rolling window reads the latest)
COMPLETED_VEHICLES_KEPT = 10_000
_IN_PROCESS: weakref.WeakSet[EcoDrivingVecEnv] = weakref.WeakSet()  # in-process envs (libsumo: one per process)


class _InProcess:
    """Same interface as a worker pipe, but runs the simulation in this process (``n_sims=1``)."""

    def __init__(self, kwargs: dict[str, Any]) -> None:
        self._replies: collections.deque[tuple[str, Any]] = collections.deque()
        self.host = SimulationHost(kwargs, self._replies.append)

    def send(self, message: tuple[str, Any]) -> None:
        cmd, data = message
        if cmd == "close":
            self.host.close()
            self._replies.append(("ok", None))
            return
        self._replies.append(self.host.handle(cmd, data))

    def recv(self) -> tuple[str, Any]:
        return self._replies.popleft()

    def poll(self, timeout: float | None = None) -> bool:
        return bool(self._replies)

    def close(self) -> None:
        pass


class EcoDrivingVecEnv(VecEnv):
    """AV slots of ``n_sims`` SUMO intersection simulations as one SB3 ``VecEnv``.

    :param scenarios: ``ScenarioSet``, sequence of ``ScenarioContext`` (or of prebuilt ``BuiltScenario``)
    :param n_sims: number of simulations (worker processes)
    :param slots_per_sim: AV slots per simulation
    :param horizon: sim episode length including the warm-up (s); IntersectionZoo uses 1000 s
    :param warmup: uncontrolled warm-up (s), excluded from the metrics
    :param step_length: SUMO step (s)
    :param seed: base seed; simulation ``k`` seeds its RNGs with ``(seed, k)``
    :param reward_config: reward weights (:class:`~mrmel_sb3.ecodriving.reward.RewardConfig`)
    :param emission_model: ``"neuralmoves"`` (default: the benchmark's MOVES surrogates, each vehicle's own
        MOVES type), ``"sumo"`` (HBEFA4), an
        :class:`EmissionModel` or a function (picklable for worker processes)
    :param start_method: multiprocessing start method (default ``forkserver`` where available, else
        ``spawn``), or ``"inprocess"`` to run a single simulation (``n_sims=1``) in this process; with
        ``backend="ray"`` it must stay ``None`` (and :attr:`start_method` is ``None``)
    :param layout: observation layout (default :class:`ObservationLayout`)
    :param cache_dir: builder cache directory
    :param lane_change_guard: apply IntersectionZoo's lane-change guard
    :param penetration: override the AV penetration of every scenario
    :param render_mode: ``"human"`` opens ``sumo-gui`` (through TraCI) for every simulation
    :param gui: same as ``render_mode="human"``
    :param max_scenario_failures: a scenario whose attempts fail this many times in a row (no finished
        episode of it in between) is excluded from sampling; when none is left,
        :class:`~mrmel_sb3.ecodriving.faults.ScenarioFailure` is raised
    :param step_timeout: a worker that does not answer a step or an episode start within this many
        seconds is killed and restarted like a dead one (``None``: wait forever)
    :param collision_action: SUMO's ``--collision.action`` (see
        :class:`~mrmel_sb3.ecodriving.simulation.SlotSimulation`; default ``"warn"``)
    :param backend: ``"local"`` (worker processes on this machine) or ``"ray"`` (each simulation a Ray
        actor, placed anywhere in a cluster; see :mod:`~mrmel_sb3.ecodriving.ray_backend`). Both give the
        same observations, rewards and metrics for the same seeds, and handle a dead worker alike
    :param ray_address: Ray address for ``backend="ray"`` (``None``: a local instance bound to 127.0.0.1,
        shut down by :meth:`close`; ``"auto"``: the cluster this machine belongs to; ``"ray://host:10001"``)
    :param handover: accept NaN actions as "SUMO's own driver acts for this AV this step" (sets
        :attr:`accepts_handover`, so that :class:`~mrmel_sb3.MRMELVecEnv` may use experts that hand over,
        such as ``"sumo"``); ``False``: NaN is refused
    """

    def __init__(
        self,
        scenarios: Any,
        n_sims: int = 1,
        slots_per_sim: int = 32,
        horizon: float = 1000.0,
        warmup: float = 25.0,
        step_length: float = 0.5,
        seed: int = 0,
        reward_config: RewardConfig | None = None,
        emission_model: EmissionModel | Callable[[EmissionInputs], np.ndarray] | str | None = None,
        start_method: str | None = None,
        layout: ObservationLayout | None = None,
        cache_dir: str | os.PathLike | None = None,
        lane_change_guard: bool = True,
        penetration: float | None = None,
        render_mode: str | None = None,
        gui: bool = False,
        max_scenario_failures: int = 3,
        step_timeout: float | None = None,
        collision_action: str = "warn",
        backend: str = "local",
        ray_address: str | None = None,
        handover: bool = False,
    ) -> None:
        if backend not in BACKENDS:
            raise ValueError(f"EcoDrivingVecEnv: backend={backend!r} is invalid; allowed: {list(BACKENDS)}")
        if backend == "ray" and start_method is not None:
            raise ValueError(
                f"EcoDrivingVecEnv: start_method={start_method!r} is for local workers; backend='ray' runs Ray actors"
            )
        if not isinstance(n_sims, int | np.integer) or n_sims < 1:
            raise ValueError(f"EcoDrivingVecEnv: n_sims={n_sims!r} is invalid; must be an integer >= 1")
        if not isinstance(slots_per_sim, int | np.integer) or slots_per_sim < 1:
            raise ValueError(f"EcoDrivingVecEnv: slots_per_sim={slots_per_sim!r} is invalid; must be an integer >= 1")
        if render_mode not in (None, "human"):
            raise ValueError(f"EcoDrivingVecEnv: render_mode={render_mode!r} is invalid; allowed None or 'human'")
        if not isinstance(max_scenario_failures, int | np.integer) or max_scenario_failures < 1:
            raise ValueError(
                f"EcoDrivingVecEnv: max_scenario_failures={max_scenario_failures!r} is invalid; must be an integer >= 1"
            )
        if step_timeout is not None and not (isinstance(step_timeout, int | float) and step_timeout > 0):
            raise ValueError(f"EcoDrivingVecEnv: step_timeout={step_timeout!r} is invalid; must be None or > 0 s")
        if not hasattr(scenarios, "sample") and (
            isinstance(scenarios, str | bytes) or not isinstance(scenarios, Sequence) or len(scenarios) == 0
        ):
            raise ValueError(
                f"EcoDrivingVecEnv: scenarios={scenarios!r} is invalid; need a ScenarioSet or a non-empty sequence"
            )
        methods = mp.get_all_start_methods()
        if backend != "ray":  # Ray actors have no start method: it stays None
            if start_method is None:
                start_method = "forkserver" if "forkserver" in methods else "spawn"
            if start_method == "inprocess" and n_sims != 1:
                raise ValueError(f"EcoDrivingVecEnv: start_method='inprocess' needs n_sims=1, got n_sims={n_sims}")
            if start_method != "inprocess" and start_method not in methods:
                raise ValueError(
                    f"EcoDrivingVecEnv: start_method={start_method!r} is invalid; allowed 'inprocess', "
                    f"{', '.join(methods)}"
                )
        self.n_sims = int(n_sims)
        self.slots_per_sim = int(slots_per_sim)
        self.layout = layout if layout is not None else ObservationLayout()
        self.render_mode = render_mode
        self.gui = bool(gui) or render_mode == "human"
        self.start_method = start_method
        self.backend = backend
        self.base_seed = int(seed)
        #: whether a NaN action hands that AV to SUMO for the step (see :func:`mrmel_sb3.experts.hands_over`)
        self.accepts_handover = bool(handover)
        self.max_scenario_failures = int(max_scenario_failures)
        self.step_timeout = None if step_timeout is None else float(step_timeout)
        self.episode_metrics: list[EpisodeMetrics] = []
        #: the latest completed vehicles of every simulation, oldest first: (approach CO2 g, travel time s, stops)
        self.completed_vehicles: collections.deque[tuple[float, float, float]] = collections.deque(
            maxlen=COMPLETED_VEHICLES_KEPT
        )
        #: vehicles completed since the env started (``completed_vehicles`` keeps the latest ones)
        self.completed_count = 0
        #: AV-steps in the control region since the env started: ``[with a slot, without one]``
        self.av_steps = np.zeros(2, dtype=np.int64)
        #: every fault: ``{"time", "sim", "scenario", "error"}`` (+ ``"excluded": True`` when it excluded the scenario)
        self.fault_log: list[dict[str, Any]] = []
        #: excluded scenarios: key (index in ``scenarios``, or name) -> ``{"scenario", "error", "failures"}``
        self.excluded_scenarios: dict[Any, dict[str, Any]] = {}
        self._failures: dict[Any, int] = {}  # consecutive failures by scenario key
        self._names: list[str] | None = None
        if isinstance(scenarios, Sequence):
            self._names = [str(getattr(getattr(c, "context", c), "name", "?")) for c in scenarios]
        common = {
            "scenarios": scenarios,
            "n_slots": self.slots_per_sim,
            "horizon": horizon,
            "warmup": warmup,
            "step_length": step_length,
            "seed": self.base_seed,
            "reward_config": reward_config,
            "emission_model": emission_model,
            "layout": self.layout,
            "gui": self.gui,
            "cache_dir": cache_dir,
            "lane_change_guard": lane_change_guard,
            "penetration": penetration,
            "collision_action": collision_action,
            "handover": self.accepts_handover,
        }
        # validate arguments here, where the error is readable (the workers would raise it later)
        SlotSimulation(**{**common, "sim_index": 0})
        # the hosts start the next episode themselves (see SimulationHost)
        self._kwargs = [{**common, "sim_index": k, "auto_restart": False} for k in range(self.n_sims)]
        self.processes: list[Any] = []
        self.remotes: list[Any] = []
        self._ctx: Any = None
        self._ray_started = False
        if backend == "ray":
            self._ray_started = init_ray(ray_address)
            import ray

            self._ray_kwargs = ray.put(self._kwargs)  # the scenario set goes to the object store once
            self.processes = [None] * self.n_sims
            self.remotes = [None] * self.n_sims
            for k in range(self.n_sims):
                self._spawn(k)
        elif start_method == "inprocess":
            if any(not getattr(env, "closed", True) for env in _IN_PROCESS):
                warnings.warn(
                    "EcoDrivingVecEnv: another start_method='inprocess' env is open in this process; libsumo runs one "
                    "simulation per process, so their simulations will clash (close it first or use worker processes)",
                    RuntimeWarning,
                    stacklevel=2,
                )
            _IN_PROCESS.add(self)
            self.remotes = [_InProcess(self._kwargs[0])]
        else:
            self._ctx = mp.get_context(start_method)
            if start_method == "forkserver":  # forked workers inherit the imports (torch...): fast (re)starts
                self._ctx.set_forkserver_preload(["mrmel_sb3.ecodriving.vec_env"])
            self.processes = [None] * self.n_sims
            self.remotes = [None] * self.n_sims
            for k in range(self.n_sims):
                self._spawn(k)
        self._alive = [True] * self.n_sims
        self._sent = [False] * self.n_sims
        self._scenario: list[tuple[Any, str | None]] = [(None, None)] * self.n_sims  # running (key, name)
        self._mirror: list[dict[str, Any] | None] = [None] * self.n_sims  # sampler state at the last start
        self._restored = False
        self.waiting = False
        self.closed = False
        observation_space = self.layout.observation_space()
        action_space = spaces.Box(low=ACTION_LOW, high=ACTION_HIGH, shape=(1,), dtype=np.float32)
        super().__init__(self.n_sims * self.slots_per_sim, observation_space, action_space)
        self._last_obs = self.layout.empty(self.num_envs)
        self._active_col = self.layout.index("active")

    # -- plumbing -----------------------------------------------------------------------------------
    def _spawn(self, k: int) -> None:
        if self.backend == "ray":
            self.remotes[k], self.processes[k] = spawn_actor(self._ray_kwargs, k)
            return
        remote, work_remote = self._ctx.Pipe()
        process = self._ctx.Process(target=serve, args=(work_remote, remote, self._kwargs[k]), daemon=True)
        process.start()
        work_remote.close()
        self.processes[k] = process
        self.remotes[k] = remote

    @property
    def worker_pids(self) -> list[int | None]:
        """Process id of each simulation's worker (``None`` in-process)."""
        return [p.pid if p is not None else None for p in self.processes] or [None] * self.n_sims

    def _recv(self, k: int, timeout: float | None = None) -> tuple[str, Any]:
        """Next reply of simulation ``k``; ``("dead", reason)`` if its process died (or timed out)."""
        remote = self.remotes[k]
        if not self.processes:
            return remote.recv()
        process = self.processes[k]
        deadline = None if timeout is None else time.monotonic() + timeout
        try:
            while not remote.poll(0.2):
                if not process.is_alive():
                    if remote.poll(0):  # replied just before exiting
                        break
                    return ("dead", self._death_reason(k))
                if deadline is not None and time.monotonic() > deadline:
                    process.kill()
                    process.join(5)
                    return ("dead", f"worker process {process.pid} did not answer within {timeout:g} s (killed)")
            return remote.recv()
        except (EOFError, OSError):
            process.join(1)
            return ("dead", self._death_reason(k))

    def _death_reason(self, k: int) -> str:
        process = self.processes[k]
        if getattr(process, "death", None):  # a Ray actor: what Ray said
            return str(process.death)
        process.join(1)
        code = process.exitcode
        if code is not None and code < 0:
            with contextlib.suppress(ValueError):
                return f"worker process {process.pid} was killed by {signal.Signals(-code).name}"
        return f"worker process {process.pid} died (exit code {code})"

    def _call(self, sims: Sequence[int], cmd: str, data: Sequence[Any] | None = None) -> list[Any]:
        for j, k in enumerate(sims):
            self._send(k, (cmd, None if data is None else data[j]))
        return [self._receive(k) for k in sims]

    def _send(self, k: int, message: tuple[str, Any]) -> None:
        self._sent[k] = False
        if not self._alive[k]:
            return
        try:
            self.remotes[k].send(message)
            self._sent[k] = True
        except (BrokenPipeError, ConnectionResetError, EOFError, OSError):
            self._alive[k] = False

    def _receive(self, k: int) -> Any:
        payload: Any  # the command's result, or the error / fault report
        status, payload = self._recv(k) if self._sent[k] else ("dead", "worker process is gone")
        if status == "dead":
            self._alive[k] = False
            raise RuntimeError(f"simulation {k}: {payload}; the next step restarts it")
        if status == "error":
            raise self._error(k, payload)
        if status == "fault":  # only step/reset/restart report faults, and they do not come here
            raise RuntimeError(f"simulation {k} failed on scenario {payload['scenario_name']!r}: {payload['error']}")
        return payload

    @staticmethod
    def _error(k: int, payload: tuple[str, str, str]) -> Exception:
        name, message, trace = payload
        if name == "ValueError":
            return ValueError(message)
        return RuntimeError(f"simulation {k} failed: {name}: {message}\n{trace}")

    def _sims_of(self, indices: VecEnvIndices) -> list[int]:
        return sorted({i // self.slots_per_sim for i in self._get_indices(indices)})

    # -- faults -------------------------------------------------------------------------------------
    def _scenarios_left(self) -> int | None:
        if self._names is None:
            return None
        excl = self.excluded_scenarios
        return sum(1 for i, name in enumerate(self._names) if i not in excl and name not in excl)

    def _record_fault(self, k: int, key: Any, name: str | None, error: str) -> dict[str, Any]:
        """Log a fault of simulation ``k`` on scenario ``key``; exclude the scenario after too many in a row."""
        entry = {"time": time.time(), "sim": k, "scenario": name, "error": error}
        self.fault_log.append(entry)
        message = f"EcoDrivingVecEnv: simulation {k} failed on scenario {name!r}: {error}"
        logger.warning(message)
        warnings.warn(f"{message}; restarting it on the next scenario", RuntimeWarning, stacklevel=4)
        if key is None:  # the worker died before drawing any scenario: not a scenario's fault
            n = self._failures[("worker", k)] = self._failures.get(("worker", k), 0) + 1
            if n >= self.max_scenario_failures:
                raise ScenarioFailure(
                    f"EcoDrivingVecEnv: the worker of simulation {k} failed {n} times before loading any scenario "
                    f"(last error: {error})"
                )
            return entry
        n = self._failures[key] = self._failures.get(key, 0) + 1
        if n < self.max_scenario_failures or key in self.excluded_scenarios:
            return entry
        what = f"scenario {name!r} failed {n} times in a row (last error: {error})"
        self.excluded_scenarios[key] = {"scenario": name, "error": error, "failures": n}
        entry["excluded"] = True
        left = self._scenarios_left()
        if (isinstance(key, tuple) and key[:1] == ("fixed",)) or left == 0:
            raise ScenarioFailure(f"EcoDrivingVecEnv: {what}; no scenario is left to sample")
        logger.warning("EcoDrivingVecEnv: %s; excluded from sampling", what)
        warnings.warn(
            f"EcoDrivingVecEnv: {what}; excluded from sampling ({left if left is not None else 'other'} scenarios "
            "left)",
            RuntimeWarning,
            stacklevel=4,
        )
        for j in range(self.n_sims):  # the others draw at their next horizon, inside their step
            if j != k and self._alive[j]:
                self._send(j, ("setattr", ("excluded_scenarios", set(self.excluded_scenarios))))
                if self._sent[j]:
                    status, _ = self._recv(j)
                    self._alive[j] = status != "dead"
        return entry

    def _on_start(self, k: int, state: dict[str, Any] | None) -> None:
        if state is not None:
            self._mirror[k] = state
            self._scenario[k] = (state["scenario_key"], state["scenario_name"])

    def _reply(self, k: int) -> tuple[str, Any]:
        """Reply to ``step``/``reset``/``restart``, after the ``starting`` notices naming the scenario loading."""
        payload: Any
        while True:
            status, payload = self._recv(k, self.step_timeout) if self._sent[k] else ("dead", "worker process is gone")
            if status != "starting":
                return status, unpack(payload)
            if payload["after_episode"]:  # the running scenario ran to its end: not failing in a row
                self._failures.pop(self._scenario[k][0], None)
            self._scenario[k] = (payload["scenario_key"], payload["scenario_name"])

    def _recover(self, k: int, status: str, payload: Any) -> tuple[np.ndarray, dict[str, Any]]:
        """Log the fault of simulation ``k`` and restart it on the next scenario (a new process if it died).

        :return: the first observations of the new episode, the (first) fault entry
        """
        first: dict[str, Any] | None = None
        for _ in range(10 * self.max_scenario_failures + 10):
            if status == "fault":
                self._mirror[k] = payload["state"]
                key, name, error = payload["scenario_key"], payload["scenario_name"], payload["error"]
                self._scenario[k] = (key, name)
            else:  # the process is gone: blame the scenario it was running or loading
                self._alive[k] = False
                (key, name), error = self._scenario[k], str(payload)
            entry = self._record_fault(k, key, name, error)
            first = first or entry
            if not self._alive[k]:
                self._revive(k)
            self._send(k, ("restart", set(self.excluded_scenarios)))
            status, payload = self._reply(k)
            if status == "ok":
                obs, state = payload
                self._on_start(k, state)
                return obs, first
            if status == "error":
                raise self._error(k, payload)
        raise ScenarioFailure(
            f"EcoDrivingVecEnv: simulation {k} could not start a scenario in {10 * self.max_scenario_failures + 10} "
            f"attempts (last: scenario {self._scenario[k][1]!r}: {self.fault_log[-1]['error']})"
        )

    def _revive(self, k: int) -> None:
        """A new worker process for simulation ``k``, with the sampler state of its last episode start."""
        old = self.processes[k]
        if old is not None and old.is_alive():
            old.kill()
        if old is not None:
            old.join(5)
        with contextlib.suppress(Exception):
            self.remotes[k].close()
        self._spawn(k)
        self._alive[k] = True
        if self._mirror[k] is not None:
            self._call([k], "method", [("set_state", (self._mirror[k],), {})])

    def _fault_outputs(self, k: int, fault: dict[str, Any]) -> tuple[np.ndarray, np.ndarray, list[dict[str, Any]]]:
        """Rewards, dones and infos of the slots of a failed simulation: every slot done, active ones truncated."""
        s = self.slots_per_sim
        prev = self._last_obs[k * s : (k + 1) * s]
        infos: list[dict[str, Any]] = []
        for i in range(s):
            info: dict[str, Any] = {"terminal_observation": prev[i].copy(), "mrmel_fault": fault}
            if prev[i, self._active_col] > 0.5:
                info["TimeLimit.truncated"] = True
            infos.append(info)
        return np.zeros(s, dtype=np.float32), np.ones(s, dtype=bool), infos

    # -- VecEnv API ---------------------------------------------------------------------------------
    def reset(self) -> np.ndarray:
        """Start a sim episode in every simulation.

        After :meth:`set_state` the seeds given to :meth:`seed` are ignored once: the restored samplers go on.
        """
        if self._restored:
            seeds: list[int | None] = [None] * self.n_sims
            self._restored = False
        else:
            seeds = [self._seeds[k * self.slots_per_sim] for k in range(self.n_sims)]
        for k in range(self.n_sims):
            if not self._alive[k]:
                self._revive(k)
            self._send(k, ("reset", seeds[k]))
        replies = [self._reply(k) for k in range(self.n_sims)]
        self.reset_infos = [{} for _ in range(self.num_envs)]
        obs = []
        for k, (status, payload) in enumerate(replies):
            if status == "error":
                raise self._error(k, payload)
            if status == "ok":
                o, state = payload
                self._on_start(k, state)
            else:
                o, fault = self._recover(k, status, payload)
                for i in range(k * self.slots_per_sim, (k + 1) * self.slots_per_sim):
                    self.reset_infos[i]["mrmel_fault"] = fault
            obs.append(o)
        self._reset_seeds()
        self._reset_options()
        self._last_obs = np.concatenate(obs, axis=0)
        return self._last_obs.astype(np.float32)

    def _check_actions(self, actions: np.ndarray) -> np.ndarray:
        arr = np.asarray(actions, dtype=np.float64)
        if arr.shape == (self.num_envs,):
            arr = arr[:, None]
        if arr.shape != (self.num_envs, 1):
            raise ValueError(
                f"EcoDrivingVecEnv: actions of shape {np.shape(actions)} are invalid; expected ({self.num_envs}, 1)"
            )
        bad, allowed = invalid_actions(arr[:, 0], self.accepts_handover)
        if len(bad):
            i = int(bad[0])
            raise ValueError(
                f"EcoDrivingVecEnv: action for env {i} (sim {i // self.slots_per_sim}, slot {i % self.slots_per_sim}) "
                f"is {arr[i, 0]}; actions must be {allowed}"
            )
        return arr

    def step_async(self, actions: np.ndarray) -> None:
        arr = self._check_actions(actions)
        per_sim = arr.reshape(self.n_sims, self.slots_per_sim, 1)
        for k in range(self.n_sims):
            self._send(k, ("step", per_sim[k]))
        self.waiting = True

    def step_wait(self) -> VecEnvStepReturn:
        replies = [self._reply(k) for k in range(self.n_sims)]
        self.waiting = False
        for k, (status, payload) in enumerate(replies):
            if status == "error":
                raise self._error(k, payload)
        all_obs, all_rewards, all_dones = [], [], []
        all_infos: list[dict[str, Any]] = []
        for k, (status, payload) in enumerate(replies):
            if status == "ok":
                obs, rewards, dones, sim_infos, state = payload
                self._on_start(k, state)
            else:  # the step failed, or the start of the next episode after it
                done_step = payload.pop("step", None) if status == "fault" else None
                obs, fault = self._recover(k, status, payload)
                if done_step is None:
                    rewards, dones, sim_infos = self._fault_outputs(k, fault)
                else:
                    rewards, dones, sim_infos = done_step
                    for info in sim_infos:
                        info["mrmel_fault"] = fault
            metrics = sim_infos[0].get("sim_episode")
            if metrics is not None:
                self.episode_metrics.append(metrics)
            progress = sim_infos[0].pop("sim_progress", None) if sim_infos else None
            if progress is not None:
                self._add_progress(progress)
            for info in sim_infos:
                info["sim_index"] = k
            all_obs.append(obs)
            all_rewards.append(rewards)
            all_dones.append(dones)
            all_infos.extend(sim_infos)
        self._last_obs = np.concatenate(all_obs, axis=0)
        return (
            self._last_obs.astype(np.float32),
            np.concatenate(all_rewards, axis=0).astype(np.float32),
            np.concatenate(all_dones, axis=0),
            all_infos,
        )

    def _add_progress(self, progress: StepProgress) -> None:
        """Take in one simulation step's completed vehicles and AV-steps."""
        self.completed_vehicles.extend(
            zip(progress.co2_per_vehicle, progress.travel_time, progress.stops_per_vehicle, strict=True)
        )
        self.completed_count += len(progress.co2_per_vehicle)
        self.av_steps += (progress.av_steps_controlled, progress.av_steps_uncontrolled)

    def close(self) -> None:
        if self.closed:
            return
        if self.waiting:
            for k in range(self.n_sims):
                if self._sent[k]:
                    self._recv(k, 30.0)
            self.waiting = False
        for k in range(self.n_sims):
            if not self._alive[k]:
                continue
            try:
                self.remotes[k].send(("close", None))
                self._recv(k, 30.0)
            except (BrokenPipeError, EOFError, ConnectionResetError, OSError):
                pass
        for process in self.processes:
            process.join(timeout=10)
            if process.is_alive():
                process.terminate()
        if self._ray_started:
            import ray

            ray.shutdown()
        self.closed = True

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        idx = list(self._get_indices(indices))
        if attr_name in ("render_mode", "layout", "slots_per_sim", "n_sims"):
            return [getattr(self, attr_name)] * len(idx)
        sims = self._sims_of(indices)
        values = dict(zip(sims, self._call(sims, "getattr", [attr_name] * len(sims))))
        return [values[i // self.slots_per_sim] for i in idx]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        sims = self._sims_of(indices)
        self._call(sims, "setattr", [(attr_name, value)] * len(sims))

    def env_method(
        self, method_name: str, *method_args: Any, indices: VecEnvIndices = None, **method_kwargs: Any
    ) -> list[Any]:
        """Call a :class:`SlotSimulation` method; slots of the same simulation share one call."""
        idx = list(self._get_indices(indices))
        sims = self._sims_of(indices)
        out = self._call(sims, "method", [(method_name, method_args, method_kwargs)] * len(sims))
        values = dict(zip(sims, out))
        return [values[i // self.slots_per_sim] for i in idx]

    def env_is_wrapped(self, wrapper_class: type[gym.Wrapper], indices: VecEnvIndices = None) -> list[bool]:

        if wrapper_class is Monitor and not getattr(self, "_warned_monitor", False):
            # SB3's evaluate_policy (and EvalCallback) ask this before counting episodes: it would count each
            # slot's dummy episode (an empty slot: reward 0, length 1) and report their mean
            self._warned_monitor = True
            warnings.warn(
                "EcoDrivingVecEnv: SB3's evaluate_policy / EvalCallback count every slot's episodes, the empty "
                "slots' dummy episodes included, and report no traffic metric; evaluate with "
                "mrmel_sb3.experiments.evaluation (run_tasks / `mrmel-sb3 evaluate`) or "
                "mrmel_sb3.experiments.train.HeldOutEvalCallback instead",
                UserWarning,
                stacklevel=2,
            )
        return [False] * len(list(self._get_indices(indices)))

    def get_images(self) -> Sequence[np.ndarray | None]:
        return [None] * self.num_envs

    def render(self, mode: str | None = None) -> np.ndarray | None:
        """``sumo-gui`` draws itself when ``render_mode="human"``; nothing to return."""
        return None

    # -- eco-driving extras -------------------------------------------------------------------------
    def metrics(self) -> list[EpisodeMetrics | None]:
        """Metrics of the last finished sim episode of each simulation (``None`` before it ends)."""
        return self._call(range(self.n_sims), "metrics")

    def current_metrics(self) -> list[EpisodeMetrics]:
        """Metrics of each simulation's running episode so far."""
        return self._call(range(self.n_sims), "current_metrics")

    def set_scenario(self, item: Any, sims: Sequence[int] | None = None) -> None:
        """Pin the scenario (context or built scenario) of the next sim episodes; ``None`` unpins.

        :param item: scenario
        :param sims: simulations to pin (default all)
        """
        sims = list(range(self.n_sims)) if sims is None else list(sims)
        self._call(sims, "set_scenario", [item] * len(sims))

    def get_state(self) -> dict[str, Any]:
        """Picklable sampler state of every simulation, for resuming a run (see :meth:`set_state`).

        Per simulation: the RNG states (scenario/episode-seed sampler and fleet-reward draws), the episode
        counter, the excluded scenarios and the scenario running; plus the env's fault bookkeeping.
        The SUMO state of the running episodes is *not* saved.
        """
        sims: list[dict[str, Any] | None] = []
        for k in range(self.n_sims):
            try:
                sims.append(self._call([k], "method", [("get_state", (), {})])[0])
            except RuntimeError:
                if self._alive[k]:
                    raise
                sims.append(self._mirror[k])  # dead since the last step: its state at its last episode start
        return {
            "version": 1,
            "n_sims": self.n_sims,
            "seed": self.base_seed,
            "sims": sims,
            "excluded_scenarios": copy.deepcopy(self.excluded_scenarios),
            "failures": dict(self._failures),
            "fault_log": copy.deepcopy(self.fault_log),
        }

    def set_state(self, state: dict[str, Any]) -> None:
        """Restore a :meth:`get_state` state: the next :meth:`reset` continues every scenario sequence.

        A resumed run does not restore the SUMO state mid-episode: :meth:`reset` starts, in each
        simulation, a fresh sim episode on the scenario (and episode seed) that the saved run would have
        drawn next. The seeds of :meth:`seed` (SB3 calls it when loading a model) are ignored at that reset.

        :param state: a state of :meth:`get_state` of an env with the same ``n_sims``
        """
        if not isinstance(state, dict) or state.get("version") != 1 or "sims" not in state:
            raise ValueError(f"EcoDrivingVecEnv.set_state: not a state of EcoDrivingVecEnv.get_state: {state!r:.200}")
        if state["n_sims"] != self.n_sims:
            raise ValueError(
                f"EcoDrivingVecEnv.set_state: the state has n_sims={state['n_sims']}, this env n_sims={self.n_sims}"
            )
        for k, sim_state in enumerate(state["sims"]):
            if sim_state is None:
                continue
            sim_state = {**sim_state, "excluded_scenarios": sorted(state["excluded_scenarios"], key=repr)}
            if not self._alive[k]:
                self._revive(k)
            self._call([k], "method", [("set_state", (sim_state,), {})])
            self._mirror[k] = sim_state
        self.excluded_scenarios = copy.deepcopy(state["excluded_scenarios"])
        self._failures = dict(state["failures"])
        self.fault_log = copy.deepcopy(state["fault_log"])
        self._restored = True

    def inject_fault(self, sim: int, kind: str) -> None:
        """Make simulation ``sim`` fail for real at its next step (tests, chaos drills).

        :param sim: simulation index
        :param kind: ``"kill"`` (SIGKILL its worker process; with Ray, ``ray.kill`` of its actor),
            ``"traci"`` (libsumo raises ``TraCIException`` in the next step) or ``"fatal"``
            (``FatalTraCIError``); see :func:`~mrmel_sb3.ecodriving.faults.inject_fault`
        """
        if kind == "kill":
            if not self.processes:
                raise ValueError("EcoDrivingVecEnv.inject_fault: kind='kill' needs worker processes, not 'inprocess'")
            if self.backend == "ray":  # as when a node is lost: Ray kills the actor, the env finds out itself
                import ray

                actor = self.processes[sim].actor
                ray.kill(actor, no_restart=True)
                for _ in range(600):  # ray.kill is asynchronous: return once the actor is gone
                    try:
                        ray.get(actor.pid.remote(), timeout=30)
                    except (ray.exceptions.RayActorError, ray.exceptions.GetTimeoutError):
                        return
                    time.sleep(0.05)
                return
            os.kill(self.processes[sim].pid, signal.SIGKILL)
            self.processes[sim].join(5)
            return
        self._call([sim], "inject", [kind])

    def __del__(self) -> None:
        if not getattr(self, "closed", True):
            with contextlib.suppress(Exception):
                self.close()
