"""The many-vehicle eco-driving env: an SB3 ``VecEnv`` whose envs are AV slots of SUMO simulations.

``num_envs = n_sims × slots_per_sim``. Each simulation (:class:`~mrmel_sb3.ecodriving.simulation.
SlotSimulation`) runs in its own worker process (libsumo holds one simulation per process), talking
through pipes like SB3's ``SubprocVecEnv``; env ``i`` is slot ``i % slots_per_sim`` of simulation
``i // slots_per_sim``. One shared policy drives every AV.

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
- more AVs than slots: the extra AVs are driven by SUMO's own model for their whole trip and counted
  in ``EpisodeMetrics.n_av_uncontrolled``.

Actions: one longitudinal acceleration per slot, ``Box(-3, 3, (1,))`` m/s²; NaN or inf raises a
``ValueError`` naming the env index.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import traceback
from collections.abc import Callable, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvIndices, VecEnvStepReturn

from mrmel_sb3.ecodriving.emissions import EmissionInputs, EmissionModel
from mrmel_sb3.ecodriving.metrics import EpisodeMetrics
from mrmel_sb3.ecodriving.observation import ObservationLayout
from mrmel_sb3.ecodriving.reward import RewardConfig
from mrmel_sb3.ecodriving.simulation import ACTION_HIGH, ACTION_LOW, SlotSimulation


def _worker(remote: Any, parent_remote: Any, kwargs: dict[str, Any]) -> None:
    """Host one :class:`SlotSimulation` and answer commands from the main process."""
    parent_remote.close()
    sim: SlotSimulation | None = None
    try:
        while True:
            try:
                cmd, data = remote.recv()
            except EOFError:
                break
            try:
                if cmd == "close":
                    remote.send(("ok", None))
                    break
                if sim is None:
                    sim = SlotSimulation(**kwargs)
                remote.send(("ok", _handle(sim, cmd, data)))
            except Exception as error:  # report to the main process, keep serving
                remote.send(("error", (type(error).__name__, str(error), traceback.format_exc())))
    finally:
        if sim is not None:
            sim.close()
        remote.close()


def _handle(sim: Any, cmd: str, data: Any) -> Any:
    if cmd == "step":
        return sim.step(data)
    if cmd == "reset":
        return sim.reset(seed=data)
    if cmd == "metrics":
        return sim.metrics()
    if cmd == "current_metrics":
        return sim.current_metrics()
    if cmd == "set_scenario":
        return sim.set_scenario(data)
    if cmd == "getattr":
        return getattr(sim, data)
    if cmd == "setattr":
        name, value = data
        return setattr(sim, name, value)
    if cmd == "method":
        name, args, kwargs = data
        return getattr(sim, name)(*args, **kwargs)
    raise ValueError(f"unknown worker command {cmd!r}")


class _InProcess:
    """Same interface as a worker pipe, but runs the simulation in this process (``n_sims=1``)."""

    def __init__(self, kwargs: dict[str, Any]) -> None:
        self.sim = SlotSimulation(**kwargs)
        self._reply: tuple[str, Any] = ("ok", None)

    def send(self, message: tuple[str, Any]) -> None:
        cmd, data = message
        if cmd == "close":
            self.sim.close()
            self._reply = ("ok", None)
            return
        try:
            self._reply = ("ok", _handle(self.sim, cmd, data))
        except Exception as error:
            self._reply = ("error", (type(error).__name__, str(error), traceback.format_exc()))

    def recv(self) -> tuple[str, Any]:
        return self._reply


class EcoDrivingVecEnv(VecEnv):
    """AV slots of ``n_sims`` SUMO intersection simulations as one SB3 ``VecEnv``.

    :param scenarios: ``ScenarioSet``, sequence of ``ScenarioContext`` (or of prebuilt ``BuiltScenario``)
    :param n_sims: number of simulations (worker processes)
    :param slots_per_sim: AV slots per simulation
    :param horizon: sim episode length including the warm-up (s); IntersectionZoo uses 1000 s
    :param warmup: uncontrolled warm-up (s), excluded from the metrics
    :param step_length: SUMO step (s)
    :param seed: base seed; simulation ``k`` seeds its RNG with ``(seed, k)``
    :param reward_config: reward weights (:class:`~mrmel_sb3.ecodriving.reward.RewardConfig`)
    :param emission_model: ``"sumo"`` (default), an :class:`EmissionModel` or a function (picklable
        for worker processes)
    :param start_method: multiprocessing start method (default ``forkserver`` where available, else
        ``spawn``), or ``"inprocess"`` to run a single simulation (``n_sims=1``) in this process
    :param layout: observation layout (default :class:`ObservationLayout`)
    :param cache_dir: builder cache directory
    :param lane_change_guard: apply IntersectionZoo's lane-change guard
    :param penetration: override the AV penetration of every scenario
    :param render_mode: ``"human"`` opens ``sumo-gui`` (through TraCI) for every simulation
    :param gui: same as ``render_mode="human"``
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
    ) -> None:
        if not isinstance(n_sims, int | np.integer) or n_sims < 1:
            raise ValueError(f"EcoDrivingVecEnv: n_sims={n_sims!r} is invalid; must be an integer >= 1")
        if not isinstance(slots_per_sim, int | np.integer) or slots_per_sim < 1:
            raise ValueError(f"EcoDrivingVecEnv: slots_per_sim={slots_per_sim!r} is invalid; must be an integer >= 1")
        if render_mode not in (None, "human"):
            raise ValueError(f"EcoDrivingVecEnv: render_mode={render_mode!r} is invalid; allowed None or 'human'")
        if not hasattr(scenarios, "sample") and (
            isinstance(scenarios, str | bytes) or not isinstance(scenarios, Sequence) or len(scenarios) == 0
        ):
            raise ValueError(
                f"EcoDrivingVecEnv: scenarios={scenarios!r} is invalid; need a ScenarioSet or a non-empty sequence"
            )
        methods = mp.get_all_start_methods()
        if start_method is None:
            start_method = "forkserver" if "forkserver" in methods else "spawn"
        if start_method == "inprocess" and n_sims != 1:
            raise ValueError(f"EcoDrivingVecEnv: start_method='inprocess' needs n_sims=1, got n_sims={n_sims}")
        if start_method != "inprocess" and start_method not in methods:
            raise ValueError(
                f"EcoDrivingVecEnv: start_method={start_method!r} is invalid; allowed 'inprocess', {', '.join(methods)}"
            )
        self.n_sims = int(n_sims)
        self.slots_per_sim = int(slots_per_sim)
        self.layout = layout if layout is not None else ObservationLayout()
        self.render_mode = render_mode
        self.gui = bool(gui) or render_mode == "human"
        self.start_method = start_method
        self.base_seed = int(seed)
        self.episode_metrics: list[EpisodeMetrics] = []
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
        }
        # validate arguments here, where the error is readable (the workers would raise it later)
        SlotSimulation(**{**common, "sim_index": 0})
        self.processes: list[Any] = []
        self.remotes: list[Any] = []
        if start_method == "inprocess":
            self.remotes = [_InProcess({**common, "sim_index": 0})]
        else:
            ctx = mp.get_context(start_method)
            pairs = [ctx.Pipe() for _ in range(self.n_sims)]
            for k, (remote, work_remote) in enumerate(pairs):
                kwargs = {**common, "sim_index": k}
                process = ctx.Process(target=_worker, args=(work_remote, remote, kwargs), daemon=True)
                process.start()
                work_remote.close()
                self.processes.append(process)
                self.remotes.append(remote)
        self.waiting = False
        self.closed = False
        observation_space = self.layout.observation_space()
        action_space = spaces.Box(low=ACTION_LOW, high=ACTION_HIGH, shape=(1,), dtype=np.float32)
        super().__init__(self.n_sims * self.slots_per_sim, observation_space, action_space)

    # -- plumbing -----------------------------------------------------------------------------------
    def _call(self, sims: Sequence[int], cmd: str, data: Sequence[Any] | None = None) -> list[Any]:
        for j, k in enumerate(sims):
            self.remotes[k].send((cmd, None if data is None else data[j]))
        return [self._receive(k) for k in sims]

    def _receive(self, k: int) -> Any:
        status, payload = self.remotes[k].recv()
        if status == "error":
            name, message, trace = payload
            if name == "ValueError":
                raise ValueError(message)
            raise RuntimeError(f"simulation {k} failed: {name}: {message}\n{trace}")
        return payload

    def _sims_of(self, indices: VecEnvIndices) -> list[int]:
        return sorted({i // self.slots_per_sim for i in self._get_indices(indices)})

    # -- VecEnv API ---------------------------------------------------------------------------------
    def reset(self) -> np.ndarray:
        seeds = [self._seeds[k * self.slots_per_sim] for k in range(self.n_sims)]
        obs = self._call(range(self.n_sims), "reset", seeds)
        self._reset_seeds()
        self._reset_options()
        self.reset_infos = [{} for _ in range(self.num_envs)]
        return np.concatenate(obs, axis=0).astype(np.float32)

    def _check_actions(self, actions: np.ndarray) -> np.ndarray:
        arr = np.asarray(actions, dtype=np.float64)
        if arr.shape == (self.num_envs,):
            arr = arr[:, None]
        if arr.shape != (self.num_envs, 1):
            raise ValueError(
                f"EcoDrivingVecEnv: actions of shape {np.shape(actions)} are invalid; expected ({self.num_envs}, 1)"
            )
        bad = np.flatnonzero(~np.isfinite(arr[:, 0]))
        if len(bad):
            i = int(bad[0])
            raise ValueError(
                f"EcoDrivingVecEnv: action for env {i} (sim {i // self.slots_per_sim}, slot {i % self.slots_per_sim}) "
                f"is {arr[i, 0]}; actions must be finite"
            )
        return arr

    def step_async(self, actions: np.ndarray) -> None:
        arr = self._check_actions(actions)
        per_sim = arr.reshape(self.n_sims, self.slots_per_sim, 1)
        for k, remote in enumerate(self.remotes):
            remote.send(("step", per_sim[k]))
        self.waiting = True

    def step_wait(self) -> VecEnvStepReturn:
        results = [self._receive(k) for k in range(self.n_sims)]
        self.waiting = False
        obs, rewards, dones, infos = zip(*results)
        all_infos: list[dict[str, Any]] = []
        for k, sim_infos in enumerate(infos):
            metrics = sim_infos[0].get("sim_episode")
            if metrics is not None:
                self.episode_metrics.append(metrics)
            for info in sim_infos:
                info["sim_index"] = k
            all_infos.extend(sim_infos)
        return (
            np.concatenate(obs, axis=0).astype(np.float32),
            np.concatenate(rewards, axis=0).astype(np.float32),
            np.concatenate(dones, axis=0),
            all_infos,
        )

    def close(self) -> None:
        if self.closed:
            return
        if self.waiting:
            for k in range(self.n_sims):
                self.remotes[k].recv()
        for remote in self.remotes:
            try:
                remote.send(("close", None))
                remote.recv()
            except (BrokenPipeError, EOFError, ConnectionResetError):
                pass
        for process in self.processes:
            process.join(timeout=10)
            if process.is_alive():
                process.terminate()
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

    def __del__(self) -> None:
        if not getattr(self, "closed", True):
            with contextlib.suppress(Exception):
                self.close()
