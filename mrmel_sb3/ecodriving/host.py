"""The host of one simulation: runs the main process's commands on a :class:`SlotSimulation`.

:class:`SimulationHost` serves one :class:`~mrmel_sb3.ecodriving.simulation.SlotSimulation` in a worker
process (:func:`serve`, the target of the env's local workers), in a Ray actor
(:mod:`~mrmel_sb3.ecodriving.ray_backend`) or in the main process (``start_method="inprocess"``), through
the simulation's public methods. Replies carry observations and infos packed for the wire
(:func:`unpack` restores them).
"""

from __future__ import annotations

import traceback
from collections.abc import Callable
from typing import Any

import numpy as np

from mrmel_sb3.ecodriving.faults import inject_fault, is_fault, one_line
from mrmel_sb3.ecodriving.simulation import SlotSimulation

__all__ = ["SimulationHost", "serve", "unpack"]


def _next_scenario(sim: SlotSimulation, after_episode: bool = False) -> dict[str, Any]:
    """The ``"starting"`` notice: the scenario the next episode start will draw (nothing is consumed)."""
    key, name = sim.peek_next_scenario()
    return {"scenario_key": key, "scenario_name": name, "after_episode": after_episode}


class _PackedObs:
    """Observations of one simulation on the wire: the occupied rows only (most slots are empty and all zeros).

    A 512-slot step pickled 99 KB, 92 KB of it the observation array; packed, a step carries the
    occupied slots' rows and their indices, so the bytes follow the AVs, not the slots.
    """

    __slots__ = ("n", "rows", "values")

    def __init__(self, obs: np.ndarray) -> None:
        self.n = len(obs)
        self.rows = np.flatnonzero(obs.any(axis=1)).astype(np.int32)
        self.values = obs[self.rows]

    def unpack(self) -> np.ndarray:
        out = np.zeros((self.n, self.values.shape[1]), dtype=self.values.dtype)
        out[self.rows] = self.values
        return out


class _PackedInfos:
    """Per-slot infos on the wire: an empty slot's ``{"terminal_observation": zeros}`` as one bit.

    The other infos (a vehicle's last observation, ``episode``, the simulation's metrics) go as they are.
    """

    __slots__ = ("empty", "other", "width")

    def __init__(self, infos: list[dict[str, Any]], empty_obs: np.ndarray) -> None:
        self.width = len(empty_obs)
        self.empty = np.fromiter(
            (len(i) == 1 and i.get("terminal_observation") is empty_obs for i in infos), dtype=bool, count=len(infos)
        )
        self.other = {k: info for k, info in enumerate(infos) if info and not self.empty[k]}

    def unpack(self) -> list[dict[str, Any]]:
        zeros = np.zeros((len(self.empty), self.width), dtype=np.float32)  # one fresh row per empty slot
        other = self.other
        return [
            {"terminal_observation": zeros[k]} if e else other.get(k, {}) for k, e in enumerate(self.empty.tolist())
        ]


def unpack(payload: Any) -> Any:
    """A reply's payload with its packed observations and infos restored (tuples and a fault's ``"step"``)."""
    if isinstance(payload, _PackedObs | _PackedInfos):
        return payload.unpack()
    if isinstance(payload, tuple):
        return tuple(unpack(x) for x in payload)
    if isinstance(payload, dict) and "step" in payload:
        return {**payload, "step": unpack(payload["step"])}
    return payload


class SimulationHost:
    """Runs the commands of the main process on one :class:`SlotSimulation` (in a worker or in-process).

    ``step``, ``reset`` and ``restart`` catch faults (:func:`~mrmel_sb3.ecodriving.faults.is_fault`):
    SUMO is closed and a ``("fault", info)`` reply is sent instead of an error. The simulation runs with
    ``auto_restart=False``: the host starts the next episode itself after the horizon, so that every
    episode start (reset, restart, horizon) is preceded by a ``("starting", scenario)`` notice and the
    main process knows which scenario was loading if the process dies. A reply carries the sampler state
    when a new episode began (the main process keeps it to restart a dead worker where the sequence was).
    """

    def __init__(self, kwargs: dict[str, Any], emit: Callable[[tuple[str, Any]], None]) -> None:
        self.kwargs = kwargs
        self.emit = emit
        self.sim: SlotSimulation | None = None
        self.reported = -1

    def handle(self, cmd: str, data: Any) -> tuple[str, Any]:
        try:
            if self.sim is None:
                self.sim = SlotSimulation(**self.kwargs)
            sim = self.sim
            if cmd == "step":
                return self._step(data)
            if cmd in ("reset", "restart"):
                if cmd == "restart":
                    sim.excluded_scenarios = set(data)
                self.emit(("starting", _next_scenario(sim)))
                if cmd == "reset":
                    return self._guarded(lambda: (_PackedObs(sim.reset(seed=data)),))
                return self._guarded(lambda: (_PackedObs(sim.restart_episode()),))
            if cmd == "inject":
                inject_fault(sim, data)
                return ("ok", None)
            return ("ok", _handle(sim, cmd, data))
        except Exception as error:  # report to the main process, keep serving
            return ("error", (type(error).__name__, str(error), traceback.format_exc()))

    def _step(self, actions: np.ndarray) -> tuple[str, Any]:
        sim = self.sim
        assert sim is not None

        def step() -> tuple[Any, ...]:
            obs, rewards, dones, infos = sim.step(actions)
            return _PackedObs(obs), rewards, dones, _PackedInfos(infos, sim.empty_observation)

        reply = self._guarded(step)
        if reply[0] != "ok" or not sim.finished:
            return reply
        # horizon or gridlock: start the next episode here (a step's results survive a failing start)
        _, rewards, dones, infos, _ = reply[1]
        self.emit(("starting", _next_scenario(sim, after_episode=True)))

        def start_next() -> tuple[_PackedObs]:
            return (_PackedObs(sim.start_next_episode()),)

        start = self._guarded(start_next)
        if start[0] == "fault":
            start[1]["step"] = (rewards, dones, infos)
            return start
        return ("ok", (start[1][0], rewards, dones, infos, start[1][1]))

    def _guarded(self, fn: Callable[[], tuple]) -> tuple[str, Any]:
        sim = self.sim
        assert sim is not None
        try:
            out = fn()
        except Exception as error:
            if not is_fault(sim, error):
                raise
            sim.abandon_episode()
            self.reported = sim.episode_count
            return (
                "fault",
                {
                    "scenario_key": sim.scenario_key,
                    "scenario_name": sim.scenario_name,
                    "error": one_line(error),
                    "trace": traceback.format_exc(),
                    "state": sim.get_state(),
                },
            )
        extra = None
        if sim.episode_count != self.reported:
            extra = sim.get_state()
            self.reported = sim.episode_count
        return ("ok", (*out, extra))

    def close(self) -> None:
        if self.sim is not None:
            self.sim.close()


def serve(remote: Any, parent_remote: Any, kwargs: dict[str, Any]) -> None:
    """Host one :class:`SlotSimulation` and answer commands from the main process."""
    parent_remote.close()
    host = SimulationHost(kwargs, remote.send)
    try:
        while True:
            try:
                cmd, data = remote.recv()
            except EOFError:
                break
            if cmd == "close":
                remote.send(("ok", None))
                break
            remote.send(host.handle(cmd, data))
    except (BrokenPipeError, ConnectionResetError, KeyboardInterrupt):
        pass
    finally:
        host.close()
        remote.close()


def _handle(sim: Any, cmd: str, data: Any) -> Any:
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
