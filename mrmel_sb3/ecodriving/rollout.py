"""A one-call evaluation loop: one simulation episode with every AV driven by one controller.

:func:`run_controller` builds a :class:`~mrmel_sb3.ecodriving.simulation.SlotSimulation` of one scenario,
drives every AV with a controller (IDM, GLOSA, an expert, a trained policy, or SUMO's own driver) and
returns the episode's :class:`~mrmel_sb3.ecodriving.metrics.EpisodeMetrics`.
"""

from __future__ import annotations

import multiprocessing as mp
import os
from collections.abc import Callable
from typing import Any

import numpy as np

from mrmel_sb3.ecodriving.experts import GLOSAExpert, IDMExpert
from mrmel_sb3.ecodriving.metrics import EpisodeMetrics
from mrmel_sb3.ecodriving.simulation import SlotSimulation

__all__ = ["Controller", "run_controller"]


#: What drives the AVs of an episode (see :func:`run_controller`).
Controller = str | Callable[[np.ndarray], np.ndarray] | None


def _make_controller(controller: Controller, layout: Any) -> Callable[[np.ndarray], np.ndarray] | None:
    if controller is None:
        return None
    if isinstance(controller, str):
        name = controller.lower()
        if name == "idm":
            return IDMExpert(layout).act
        if name == "glosa":
            return GLOSAExpert(layout).act
        raise ValueError(
            f"run_controller: controller={controller!r} is invalid; use 'idm', 'glosa', a callable or None"
        )
    act = getattr(controller, "act", None)
    if callable(act):
        # an expert that hands over (``"sumo"``) drives by leaving the AVs to SUMO, not by its estimate
        return None if getattr(controller, "hands_over", False) else act
    if callable(controller):
        return controller
    raise ValueError(f"run_controller: controller={controller!r} is invalid; use 'idm', 'glosa', a callable or None")


def run_controller(
    built_or_context: Any,
    controller: Controller,
    seed: int = 0,
    horizon: float = 1000.0,
    penetration: float | None = None,
    warmup: float = 25.0,
    step_length: float = 0.5,
    n_slots: int = 512,
    emission_model: Any = None,
    cache_dir: str | os.PathLike | None = None,
    lane_change_guard: bool = True,
    in_subprocess: bool = False,
    on_step: Callable[[Any], None] | None = None,
) -> EpisodeMetrics:
    """Run one sim episode with every AV driven by one controller, and return its metrics.

    :param built_or_context: a ``ScenarioContext`` (built with ``seed``) or a ``BuiltScenario``
    :param controller: ``"idm"``, ``"glosa"``, an expert (``.act``), a function ``obs -> actions`` of shape
        ``(n_slots, 1)`` (e.g. a trained policy's ``predict`` wrapper), or ``None`` to leave the AVs to
        SUMO's own driver. A controller with ``hands_over = True`` may return
        :data:`~mrmel_sb3.experts.HAND_OVER` for an AV to leave it to SUMO for that step (an MRMEL model whose
        pool holds ``"sumo"``); an expert with it drives as ``None``. A controller with an
        ``end_episodes(rows)`` method is told the slots whose vehicle left after each step
    :param seed: episode seed (demand and SUMO)
    :param horizon: episode length including the warm-up (s)
    :param penetration: override the context's AV penetration (``0.0`` gives the all-human baseline;
        needs a context)
    :param warmup: warm-up (s)
    :param step_length: SUMO step (s)
    :param n_slots: slots (AVs beyond it are left to SUMO; the default covers any realistic scenario)
    :param emission_model: emission model (default NeuralMOVES, see
        :func:`~mrmel_sb3.ecodriving.simulation.make_emission_model`)
    :param cache_dir: builder cache directory
    :param lane_change_guard: apply the lane-change guard
    :param in_subprocess: run in a fresh process (libsumo holds one simulation per process); the
        controller must then be picklable
    :param on_step: called with the simulation after every step (e.g. a trajectory recorder); runs in the
        process of the simulation
    :return: the episode's metrics
    """
    kwargs = {
        "controller": controller,
        "seed": seed,
        "horizon": horizon,
        "penetration": penetration,
        "warmup": warmup,
        "step_length": step_length,
        "n_slots": n_slots,
        "emission_model": emission_model,
        "cache_dir": cache_dir,
        "lane_change_guard": lane_change_guard,
        "on_step": on_step,
    }
    if in_subprocess:
        ctx = mp.get_context("forkserver" if "forkserver" in mp.get_all_start_methods() else "spawn")
        with ctx.Pool(1) as pool:
            return pool.apply(_run_controller, (built_or_context,), kwargs)
    return _run_controller(built_or_context, **kwargs)


def _run_controller(
    item: Any,
    controller: Controller,
    seed: int,
    horizon: float,
    penetration: float | None,
    warmup: float,
    step_length: float,
    n_slots: int,
    emission_model: Any,
    cache_dir: str | os.PathLike | None,
    lane_change_guard: bool,
    on_step: Callable[[Any], None] | None = None,
) -> EpisodeMetrics:
    if not isinstance(seed, int | np.integer) or seed < 0:
        raise ValueError(f"run_controller: seed={seed!r} is invalid; must be an integer >= 0")
    sim = SlotSimulation(
        [item],
        n_slots=n_slots,
        horizon=horizon,
        warmup=warmup,
        step_length=step_length,
        seed=int(seed),
        emission_model=emission_model,
        cache_dir=cache_dir,
        lane_change_guard=lane_change_guard,
        penetration=penetration,
        auto_restart=False,
        # a controller whose pool hands steps over to SUMO returns HAND_OVER for those AVs
        handover=bool(getattr(controller, "hands_over", False)),
    )
    act = _make_controller(controller, sim.layout)
    # a controller with per-slot state learns which slots' vehicles left
    end_episodes = getattr(controller, "end_episodes", None)
    try:
        obs = sim.reset(episode_seed=int(seed))
        while True:
            actions = None if act is None else np.asarray(act(obs), dtype=np.float64).reshape(sim.n_slots, 1)
            obs, _, dones, infos = sim.step(actions)
            if end_episodes is not None and dones.any():
                end_episodes(np.flatnonzero(dones))
            if on_step is not None:
                on_step(sim)
            if "sim_episode" in infos[0]:
                return infos[0]["sim_episode"]
    finally:
        sim.close()
