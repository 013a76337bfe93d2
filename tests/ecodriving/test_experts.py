"""IDM and GLOSA experts on hand-made observations (closed-loop kinematics where it matters)."""

from __future__ import annotations

import numpy as np
import pytest
from gymnasium import spaces

from mrmel_sb3.ecodriving.experts import GLOSAExpert, IDMExpert, idm_acceleration, paper_expert_pool
from mrmel_sb3.ecodriving.observation import FAR_GAP, ObservationLayout
from mrmel_sb3.experts import ConstantExpert, ZeroExpert

LAYOUT = ObservationLayout()


def make_obs(
    speed: float,
    distance: float,
    phase: str = "green",
    time_to_switch: float = 30.0,
    time_to_green: float = 0.0,
    speed_limit: float = 13.4,
    red_time: float = 30.0,
    leader_gap: float = FAR_GAP,
    leader_speed: float = 0.0,
    active: float = 1.0,
) -> np.ndarray:
    lay = LAYOUT
    obs = lay.empty(1)[0]

    def put(name: str, value: float) -> None:
        obs[lay.index(name)] = value / lay.scale(name)

    put("speed", speed)
    put("stop_line_distance", distance)
    obs[lay.index("phase") + ("green", "yellow", "red").index(phase)] = 1.0
    put("time_to_switch", time_to_switch)
    put("time_to_green", time_to_green)
    put("speed_limit", speed_limit)
    put("red_time", red_time)
    put("leader_gap", leader_gap)
    put("leader_speed", leader_speed)
    put("active", active)
    return obs


def drive(expert, speed: float, distance: float, steps: int, dt: float = 0.5, **kw) -> tuple[list, list]:
    """Integrate v, d under the expert (signal state fixed, times counted down)."""
    vs, ds = [speed], [distance]
    t_green = kw.pop("time_to_green", 0.0)
    for _ in range(steps):
        obs = make_obs(vs[-1], ds[-1], time_to_green=max(t_green, 0.0), **kw)[None]
        a = float(expert.act(obs)[0, 0])
        v = max(vs[-1] + a * dt, 0.0)
        ds.append(ds[-1] - 0.5 * (vs[-1] + v) * dt)
        vs.append(v)
        t_green -= dt
    return vs, ds


def test_idm_formula_free_road_and_standing_leader():
    a = idm_acceleration(np.array([0.0, 13.4]), np.array([np.inf, np.inf]), np.zeros(2), np.full(2, 13.4))
    assert a[0] == pytest.approx(0.74)
    assert a[1] == pytest.approx(0.0, abs=1e-9)
    close = idm_acceleration(np.array([10.0]), np.array([5.0]), np.array([0.0]), np.array([13.4]))
    assert close[0] < -3.0


def test_idm_stops_for_red_light():
    idm = IDMExpert(LAYOUT)
    vs, ds = drive(idm, speed=12.0, distance=120.0, steps=200, phase="red", time_to_switch=500.0)
    assert vs[-1] < 0.2
    assert min(ds) >= 0.0  # never crosses the stop line
    assert ds[-1] < 10.0  # but gets close to it


def test_idm_ignores_green_and_far_leader():
    idm = IDMExpert(LAYOUT)
    a = idm.act(np.stack([make_obs(10.0, 30.0, "green"), make_obs(10.0, 30.0, "red")]))
    assert a[0, 0] > 0.3 and a[1, 0] < 0.0
    # yellow too close to stop: go on
    a = idm.act(make_obs(12.0, 5.0, "yellow")[None])
    assert a[0, 0] > 0.0


def test_idm_follows_leader():
    idm = IDMExpert(LAYOUT)
    a = idm.act(np.stack([make_obs(10.0, 200.0, leader_gap=8.0, leader_speed=2.0), make_obs(10.0, 200.0)]))
    assert a[0, 0] < -1.0 and a[1, 0] > 0.0


def test_glosa_glides_to_arrive_at_green():
    glosa = GLOSAExpert(LAYOUT)
    target, must_stop = glosa.target_speed(make_obs(12.0, 100.0, "red", time_to_switch=10.0, time_to_green=10.0)[None])
    assert target[0] == pytest.approx(10.0) and not must_stop[0]
    a = glosa.act(make_obs(12.0, 100.0, "red", time_to_switch=10.0, time_to_green=10.0)[None])
    assert -3.0 <= a[0, 0] < 0.0
    # closed loop: arrives around the start of green without stopping
    vs, ds = drive(glosa, 12.0, 100.0, 40, phase="red", time_to_switch=40.0, time_to_green=12.0)
    assert min(vs) > 2.0
    crossed = next(i for i, d in enumerate(ds) if d <= 0)
    assert crossed * 0.5 >= 11.0


def test_glosa_speeds_within_limits():
    glosa = GLOSAExpert(LAYOUT, min_speed=2.0)
    rng = np.random.default_rng(0)
    obs = np.stack(
        [
            make_obs(
                float(rng.uniform(0, 15)),
                float(rng.uniform(-50, 400)),
                str(rng.choice(["green", "yellow", "red"])),
                time_to_switch=float(rng.uniform(0, 60)),
                time_to_green=float(rng.uniform(0, 60)),
                speed_limit=float(rng.uniform(8, 20)),
            )
            for _ in range(500)
        ]
    )
    target, must_stop = glosa.target_speed(obs)
    limit = LAYOUT.raw(obs, "speed_limit")
    assert (target <= limit + 1e-9).all()
    assert (target[~must_stop] >= 0).all()
    assert (target[~must_stop & (LAYOUT.raw(obs, "stop_line_distance") > 0)] >= 2.0 - 1e-9).all()
    a = glosa.act(obs)
    assert a.shape == (500, 1) and (a >= -3.0).all() and (a <= 3.0).all()


def test_glosa_stops_when_no_glide_is_possible():
    glosa = GLOSAExpert(LAYOUT)
    # 30 m away, green in 60 s: 0.5 m/s < min speed -> smooth stop before the line
    vs, ds = drive(glosa, 10.0, 30.0, 60, phase="red", time_to_switch=60.0, time_to_green=60.0)
    assert vs[-1] < 0.5 and min(ds) >= -0.5


def test_glosa_green_goes_at_limit():
    a = GLOSAExpert(LAYOUT).act(make_obs(8.0, 50.0, "green", time_to_switch=20.0)[None])
    assert a[0, 0] > 0.5


def test_empty_slots_get_zero_and_space_checks():
    for expert in (IDMExpert(LAYOUT), GLOSAExpert(LAYOUT)):
        out = expert.act(np.stack([make_obs(5.0, 50.0, "red", active=0.0), make_obs(5.0, 50.0, "red")]))
        assert out.shape == (2, 1) and out.dtype == np.float32
        assert out[0, 0] == 0.0
        expert.check_observation_space(LAYOUT.observation_space())
        with pytest.raises(ValueError, match="cannot read observation space"):
            expert.check_observation_space(spaces.Box(-1, 1, (LAYOUT.size - 1,)))
        with pytest.raises(ValueError, match="observation batch"):
            expert.act(np.zeros((2, 3)))


def test_expert_parameter_validation():
    with pytest.raises(ValueError, match="time_headway"):
        IDMExpert(time_headway=0.0)
    with pytest.raises(ValueError, match="tau"):
        GLOSAExpert(tau=-1.0)
    with pytest.raises(ValueError, match="bounds"):
        IDMExpert(min_accel=1.0)


def test_paper_pool():
    pool = paper_expert_pool(LAYOUT)
    assert [e.name for e in pool] == ["glosa", "idm", "const_acc", "const_dec", "zero"]
    assert isinstance(pool[2], ConstantExpert) and isinstance(pool[4], ZeroExpert)
    obs = np.stack([make_obs(5.0, 50.0)] * 3)
    for e in pool:
        assert np.asarray(e.act(obs)).shape == (3, 1)
