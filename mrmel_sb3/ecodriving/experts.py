"""Eco-driving nominal controllers: IDM and GLOSA, vectorised over AV slots.

Both read named fields of :class:`~mrmel_sb3.ecodriving.observation.ObservationLayout` (physical
values are recovered with :meth:`ObservationLayout.raw`) and return longitudinal accelerations in
m/s², shape ``(n_envs, 1)``, clipped to ``[min_accel, max_accel]`` (the env's action bounds by
default). Empty slots (``active == 0``) get 0.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces

from mrmel_sb3.ecodriving.builder import AV_PARAMS
from mrmel_sb3.ecodriving.observation import FAR_GAP, ObservationLayout
from mrmel_sb3.experts import Expert, paper_generic_experts
from mrmel_sb3.registry import ExpertContext, call_checked, register_expert

#: Action bounds of the eco-driving env (m/s²): see :mod:`mrmel_sb3.ecodriving.simulation`.
MIN_ACCEL = -3.0
MAX_ACCEL = 3.0


def _clip(x: np.ndarray, low: float | np.ndarray, high: float | np.ndarray) -> np.ndarray:
    """``np.clip`` without its dispatch overhead (it dominates on arrays of a few hundred entries)."""
    return np.minimum(np.maximum(x, low), high)


def _as_batch(obs: Any, layout: ObservationLayout, who: str) -> np.ndarray:
    arr = np.asarray(obs, dtype=np.float64)
    if arr.ndim == 1:
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != layout.size:
        raise ValueError(f"{who}: observation batch of shape {np.shape(obs)} is invalid; expected (n, {layout.size})")
    return arr


class _LayoutExpert:
    """Common part of the layout-reading experts."""

    name = "layout_expert"

    def __init__(self, layout: ObservationLayout | None, min_accel: float, max_accel: float) -> None:
        if not min_accel < 0 < max_accel:
            raise ValueError(
                f"{type(self).__name__}: bounds [{min_accel}, {max_accel}] are invalid; need min_accel < 0 < max_accel"
            )
        self.layout = layout if layout is not None else ObservationLayout()
        self.min_accel = float(min_accel)
        self.max_accel = float(max_accel)

    def check_observation_space(self, space: spaces.Space) -> None:
        """Refuse any space that is not a flat Box of this layout's size.

        :param space: observation space of the wrapped VecEnv
        """
        self.layout.check_space(space, who=f"expert {self.name!r}")

    def _finish(self, accel: np.ndarray, obs: np.ndarray) -> np.ndarray:
        active = obs[:, self.layout.index("active")] > 0.5
        accel = np.where(active, _clip(accel, self.min_accel, self.max_accel), 0.0)
        return accel.astype(np.float32)[:, None]


def idm_acceleration(
    speed: np.ndarray,
    gap: np.ndarray,
    leader_speed: np.ndarray,
    desired_speed: np.ndarray,
    max_accel: float = 0.74,
    comfort_decel: float = 1.67,
    min_gap: float = 2.2,
    time_headway: float = 0.3,
    delta: float = 4.0,
) -> np.ndarray:
    """Intelligent Driver Model acceleration (Treiber & Kesting), vectorised.

    :param speed: ego speeds, m/s
    :param gap: bumper-to-bumper gaps to the leader, m (``inf`` for a free road)
    :param leader_speed: leader speeds, m/s
    :param desired_speed: desired speeds (speed limits), m/s
    :param max_accel: ``a``, m/s²
    :param comfort_decel: ``b``, m/s²
    :param min_gap: ``s0``, m
    :param time_headway: ``T``, s
    :param delta: acceleration exponent
    :return: accelerations, m/s²
    """
    v = np.maximum(speed, 0.0)
    v0 = np.maximum(desired_speed, 0.1)
    dv = v - leader_speed
    s_star = min_gap + np.maximum(0.0, v * time_headway + v * dv / (2.0 * np.sqrt(max_accel * comfort_decel)))
    s = np.maximum(gap, 0.1)
    interaction = np.where(np.isfinite(s), (s_star / s) ** 2, 0.0)
    return max_accel * (1.0 - (v / v0) ** delta - interaction)


def idm_step_acceleration(
    speed: np.ndarray,
    gap: np.ndarray,
    leader_speed: np.ndarray,
    desired_speed: np.ndarray,
    step_length: float = 0.5,
    stepping: float = 0.25,
    **params: float,
) -> np.ndarray:
    """Mean IDM acceleration over one simulation step, integrated in sub-steps as SUMO does.

    SUMO integrates its IDM in sub-steps of ``idmStepping`` (0.25 s by default) with the leader at constant
    speed; one explicit Euler step of 0.5 s with a 0.3 s headway oscillates in queues (measured: twice the
    CO2 of SUMO's own IDM drivers). This returns ``(v(t + dt) - v(t)) / dt`` of that integration.

    :param speed: ego speeds, m/s
    :param gap: bumper-to-bumper gaps, m (``inf``: free road)
    :param leader_speed: leader speeds, m/s
    :param desired_speed: desired speeds, m/s
    :param step_length: simulation step ``dt``, s
    :param stepping: sub-step length, s (SUMO's ``idmStepping``)
    :param params: IDM parameters of :func:`idm_acceleration`
    :return: accelerations, m/s²
    """
    n_sub = max(1, round(step_length / stepping))
    h = step_length / n_sub
    v0 = np.maximum(np.asarray(speed, dtype=np.float64), 0.0)
    v = v0.copy()
    s = np.asarray(gap, dtype=np.float64).copy()
    for _ in range(n_sub):
        a = idm_acceleration(v, s, leader_speed, desired_speed, **params)
        v_new = np.maximum(v + a * h, 0.0)
        s = s - (0.5 * (v + v_new) - leader_speed) * h  # inf stays inf
        v = v_new
    return (v - v0) / step_length


class IDMExpert(_LayoutExpert):
    """The paper's human-like driver: IDM on the own-lane leader and the signal.

    A red signal, and a yellow one the vehicle can still stop for with ``comfort_decel``
    (``d ≥ v² / (2b)``), acts as a standing leader at the stop line while the vehicle is before it
    (``stop_line_distance > 0``); the effective leader is the nearer of that and the real leader.
    A missing leader (gap ≥ 250 m, the layout's far value) is a free road. The desired speed is the
    approach speed limit. Defaults are the human drivers' parameters, IntersectionZoo's calibrated car
    (a = 0.74 m/s², b = 1.67 m/s², s0 = 2.2 m, T = 0.3 s, δ = 4), so that the expert drives like the humans
    it stands for (checked against SUMO's own IDM in ``tests/ecodriving/test_idm_vs_sumo.py``).

    :param layout: observation layout (default layout when ``None``)
    :param max_accel: IDM ``a``, m/s²
    :param comfort_decel: IDM ``b``, m/s²
    :param min_gap: IDM ``s0``, m
    :param time_headway: IDM ``T``, s
    :param delta: IDM exponent
    :param min_accel: lower clip of the output, m/s²
    :param max_output: upper clip of the output, m/s²
    :param name: name used in logs
    :param step_length: simulation step the acceleration is held for, s
    :param stepping: IDM integration sub-step, s (SUMO's ``idmStepping``; see :func:`idm_step_acceleration`)
    """

    def __init__(
        self,
        layout: ObservationLayout | None = None,
        max_accel: float = 0.74,
        comfort_decel: float = 1.67,
        min_gap: float = 2.2,
        time_headway: float = 0.3,
        delta: float = 4.0,
        min_accel: float = MIN_ACCEL,
        max_output: float = MAX_ACCEL,
        name: str = "idm",
        step_length: float = 0.5,
        stepping: float = 0.25,
    ) -> None:
        super().__init__(layout, min_accel, max_output)
        if not (step_length > 0 and stepping > 0):
            raise ValueError(
                f"IDMExpert: step_length={step_length}, stepping={stepping} are invalid; both must be > 0 s"
            )
        self.step_length = float(step_length)
        self.stepping = float(stepping)
        for label, value in (
            ("max_accel", max_accel),
            ("comfort_decel", comfort_decel),
            ("time_headway", time_headway),
            ("delta", delta),
        ):
            if not value > 0:
                raise ValueError(f"IDMExpert: {label}={value} is invalid; must be > 0")
        if not min_gap >= 0:
            raise ValueError(f"IDMExpert: min_gap={min_gap} is invalid; must be >= 0")
        self.params = {
            "max_accel": float(max_accel),
            "comfort_decel": float(comfort_decel),
            "min_gap": float(min_gap),
            "time_headway": float(time_headway),
            "delta": float(delta),
        }
        self.name = name

    def acceleration(self, obs: np.ndarray) -> np.ndarray:
        """Unclipped IDM accelerations (m/s²) for a batch, shape ``(n,)``.

        :param obs: observation batch
        """
        lay = self.layout
        obs = _as_batch(obs, lay, self.name)
        v = lay.raw(obs, "speed")
        d = lay.raw(obs, "stop_line_distance")
        phase = obs[:, lay.slice("phase")]
        gap = lay.raw(obs, "leader_gap")
        lead_v = lay.raw(obs, "leader_speed")
        gap = np.where(gap >= FAR_GAP - 1e-6, np.inf, gap)
        b = self.params["comfort_decel"]
        red = phase[:, 2] > 0.5
        yellow_stoppable = (phase[:, 1] > 0.5) & (d >= v**2 / (2.0 * b))
        light = (d > 0) & (red | yellow_stoppable)
        use_light = light & (d < gap)
        gap = np.where(use_light, d, gap)
        lead_v = np.where(use_light, 0.0, lead_v)
        return idm_step_acceleration(
            v, gap, lead_v, lay.raw(obs, "speed_limit"), self.step_length, self.stepping, **self.params
        )

    def act(self, obs: Any) -> np.ndarray:
        batch = _as_batch(obs, self.layout, self.name)
        return self._finish(self.acceleration(batch), batch)

    def __repr__(self) -> str:
        return f"IDMExpert({', '.join(f'{k}={v:g}' for k, v in self.params.items())}, name={self.name!r})"


class GLOSAExpert(_LayoutExpert):
    """Green Light Optimal Speed Advisory: glide so as to arrive at the stop line as it turns green.

    Before the stop line (``stop_line_distance = d > 0``):

    - green, and the line is reachable at the speed limit before the green ends: go at the speed limit;
    - otherwise (red, yellow, or a green that ends too soon) with ``T`` the time to the next green
      (``time_to_green``, or ``time_to_switch + red_time`` during a green that cannot be made): the
      target speed is ``d / T``; above the speed limit it is capped there; below ``min_speed`` no glide
      is possible and the vehicle comes to a smooth stop at the line (constant deceleration
      ``v² / (2 (d − stop_margin))``, at most ``max_decel``).

    After the stop line the target is the speed limit. Accelerations track the target speed with a
    time constant ``tau`` and are clipped to ``[−max_decel, max_accel_glosa]``. Surrounding vehicles
    are ignored, as in the paper (SUMO's safe speed still prevents collisions).

    :param layout: observation layout
    :param min_speed: lowest glide speed, m/s
    :param tau: speed-tracking time constant, s
    :param max_accel_glosa: largest acceleration GLOSA asks for, m/s²
    :param max_decel: largest deceleration GLOSA asks for (a magnitude), m/s²
    :param stop_margin: distance before the line where a stopping vehicle aims to stand, m
    :param min_accel: lower clip of the output, m/s²
    :param max_output: upper clip of the output, m/s²
    :param name: name used in logs
    """

    def __init__(
        self,
        layout: ObservationLayout | None = None,
        min_speed: float = 2.0,
        tau: float = 2.0,
        max_accel_glosa: float = 1.5,
        max_decel: float = 3.0,
        stop_margin: float = 1.0,
        min_accel: float = MIN_ACCEL,
        max_output: float = MAX_ACCEL,
        name: str = "glosa",
    ) -> None:
        super().__init__(layout, min_accel, max_output)
        for label, value in (("tau", tau), ("max_accel_glosa", max_accel_glosa), ("max_decel", max_decel)):
            if not value > 0:
                raise ValueError(f"GLOSAExpert: {label}={value} is invalid; must be > 0")
        if not min_speed >= 0:
            raise ValueError(f"GLOSAExpert: min_speed={min_speed} is invalid; must be >= 0")
        if not stop_margin >= 0:
            raise ValueError(f"GLOSAExpert: stop_margin={stop_margin} is invalid; must be >= 0")
        self.min_speed = float(min_speed)
        self.tau = float(tau)
        self.max_accel_glosa = float(max_accel_glosa)
        self.max_decel = float(max_decel)
        self.stop_margin = float(stop_margin)
        self.name = name

    def target_speed(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Advised speed (m/s) and whether the vehicle must stop instead, shape ``(n,)`` each.

        :param obs: observation batch
        """
        lay = self.layout
        obs = _as_batch(obs, lay, self.name)
        d = lay.raw(obs, "stop_line_distance")
        v_max = np.maximum(lay.raw(obs, "speed_limit"), 0.1)
        phase = obs[:, lay.slice("phase")]
        green = phase[:, 0] > 0.5
        t_switch = lay.raw(obs, "time_to_switch")
        t_green = lay.raw(obs, "time_to_green")
        red_time = lay.raw(obs, "red_time")
        before = d > 0
        makes_green = green & (d <= v_max * t_switch)
        wait = np.where(green, t_switch + red_time, t_green)
        glide = d / np.maximum(wait, 1e-3)
        target = np.where(makes_green | ~before, v_max, np.minimum(glide, v_max))
        must_stop = before & ~makes_green & (glide < self.min_speed)
        return target, must_stop

    def act(self, obs: Any) -> np.ndarray:
        lay = self.layout
        batch = _as_batch(obs, lay, self.name)
        v = lay.raw(batch, "speed")
        d = lay.raw(batch, "stop_line_distance")
        target, must_stop = self.target_speed(batch)
        track = _clip((target - v) / self.tau, -self.max_decel, self.max_accel_glosa)
        room = np.maximum(d - self.stop_margin, 0.1)
        stop = -np.minimum(v**2 / (2.0 * room), self.max_decel)
        accel = np.where(must_stop, stop, track)
        return self._finish(accel, batch)

    def __repr__(self) -> str:
        return f"GLOSAExpert(min_speed={self.min_speed:g}, tau={self.tau:g}, name={self.name!r})"


def av_idm_params() -> dict[str, float]:
    """:class:`IDMExpert` keyword arguments of the AV vType (IntersectionZoo's AV: a 2.6 m/s², b 4.5 m/s²,
    T 1.0 s, s0 2.0 m), the IDM that SUMO's driver of an AV computes."""
    return {
        "max_accel": AV_PARAMS["accel"],
        "comfort_decel": AV_PARAMS["decel"],
        "time_headway": AV_PARAMS["tau"],
        "min_gap": AV_PARAMS["min_gap"],
    }


class SUMODriverExpert(IDMExpert):
    """SUMO's own driver of the AV vType: choosing it hands the step over to SUMO (``hands_over = True``).

    When MRMEL chooses this expert for an AV, the AV gets no command for that step and SUMO drives it, as it
    drives an AV left to itself (the table's "AVs left to SUMO" row), with its junction, signal and leader
    logic; the residual is not applied. ``act`` returns IDM with the AV vType's parameters (what
    ``"idm_av"`` returns): SUMO's car-following model, the estimate the policy sees as this expert's
    nominal action. The env must accept the handover (``EcoDrivingVecEnv(handover=True)``; the experiment
    configs set it when the pool holds such an expert). Not in the paper's pool.

    :param layout: observation layout (default layout when ``None``)
    :param name: name used in logs
    :param kwargs: IDM parameters of the estimate (default: the AV vType's, see :class:`IDMExpert`)
    """

    hands_over = True

    def __init__(self, layout: ObservationLayout | None = None, name: str = "sumo", **kwargs: Any) -> None:
        super().__init__(layout, name=name, **{**av_idm_params(), **kwargs})

    def __repr__(self) -> str:
        return f"SUMODriverExpert(name={self.name!r})"


def paper_expert_pool(layout: ObservationLayout | None = None) -> list[Any]:
    """The paper's five nominal policies, in its order: GLOSA, IDM, +0.1, −0.1, zero.

    :param layout: the env's observation layout (default layout when ``None``)
    """
    layout = layout if layout is not None else ObservationLayout()
    return [GLOSAExpert(layout), IDMExpert(layout), *paper_generic_experts()]


# The eco-driving experts by name (``MRMELVecEnv(venv, ["glosa", "idm"])``, the configs' ``experts:``),
# registered into the core registry when this package is imported.
def _layout(context: ExpertContext) -> ObservationLayout:
    return context.layout if context.layout is not None else ObservationLayout()


def _glosa(context: ExpertContext, kwargs: dict[str, Any]) -> Expert:
    return call_checked("'glosa'", GLOSAExpert, {"layout": _layout(context), **kwargs})


def _idm(context: ExpertContext, kwargs: dict[str, Any]) -> Expert:
    return call_checked("'idm'", IDMExpert, {"layout": _layout(context), **kwargs})


def _idm_av(context: ExpertContext, kwargs: dict[str, Any]) -> Expert:
    # What SUMO does with an AV left to itself: its IDM with the AV vType's parameters (not in the paper's
    # pool, whose IDM is the human driver).
    defaults = {**av_idm_params(), "name": "idm_av"}
    return call_checked("'idm_av'", IDMExpert, {"layout": _layout(context), **defaults, **kwargs})


def _sumo(context: ExpertContext, kwargs: dict[str, Any]) -> Expert:
    return call_checked("'sumo'", SUMODriverExpert, {"layout": _layout(context), **kwargs})


#: The names this module registers, in the paper's order (``idm_av`` and ``sumo`` are ours).
ECO_EXPERTS: tuple[str, ...] = ("glosa", "idm", "idm_av", "sumo")
for _name, _builder in zip(ECO_EXPERTS, (_glosa, _idm, _idm_av, _sumo), strict=True):
    register_expert(_name, _builder)
