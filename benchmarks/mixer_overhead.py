"""Overhead of the expert mixer per VecEnv step, and the cost of the eco-driving experts.

Part 1, ``MRMELVecEnv`` over a fast inner VecEnv against that inner VecEnv alone, measured side by side
(alternating repetitions, median of each), for K = 1 (``[zero]``, multi-task RL) and K = 5 (the paper's
pool: GLOSA, IDM, +0.1, -0.1, zero) and n_envs = 8, 64, 256. Two inner VecEnvs:

- ``replay``: one numpy VecEnv replaying eco-driving observations recorded from a real SUMO run (its
  step is a few array copies, so the ratio shows the mixer's absolute cost at its most visible);
- ``dummy``: SB3's ``DummyVecEnv`` over as many single-env replays (a Python loop per env, as with a
  plain gymnasium env).

The wrapped step includes everything the wrapper does: expert evaluation on the new observation, the
action arithmetic (hard gating), statistics and the ``infos`` bookkeeping. Times are µs per VecEnv step.

Part 2, each eco-driving expert's ``act`` on recorded observations, µs per 1000 slots (batches of 8, 64,
256 and 1024 rows, so fixed per-call costs show).

Writes ``mixer_overhead.csv`` and ``report.md`` to ``benchmarks/results/mixer_overhead/``.

    python benchmarks/mixer_overhead.py            # about a minute
    python benchmarks/mixer_overhead.py --repeats 9 --steps 400
"""

from __future__ import annotations

import argparse
import csv
import platform
import statistics
import sys
import time
import warnings
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv

DEFAULT_OUT = Path(__file__).resolve().parent / "results" / "mixer_overhead"
N_ENVS = (8, 64, 256)
POOLS = {1: ("zero",), 5: ("glosa", "idm", "const_acc", "const_dec", "zero")}


# Observations --------------------------------------------------------------------------------------
def record_observations(n_slots: int = 64, steps: int = 300, seed: int = 0) -> np.ndarray:
    """Observations of a real SUMO run (IDM-driven AVs in every slot of a busy intersection), active and empty.

    :param n_slots: slots of the simulation
    :param steps: env steps recorded
    :param seed: simulation seed
    """
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from ecodriving_speed import benchmark_context

    from mrmel_sb3.ecodriving.experts import IDMExpert
    from mrmel_sb3.ecodriving.vec_env import EcoDrivingVecEnv

    env = EcoDrivingVecEnv(
        [benchmark_context(penetration=1.0)],
        n_sims=1,
        slots_per_sim=n_slots,
        horizon=25.0 + steps * 0.5 + 10,
        warmup=25.0,
        seed=seed,
        start_method="inprocess",
    )
    idm = IDMExpert(env.layout)
    obs = env.reset()
    bank = []
    for _ in range(steps):
        obs, _, _, _ = env.step(idm.act(obs))
        bank.append(obs.copy())
    env.close()
    return np.concatenate(bank, axis=0)


class ReplayVecEnv(VecEnv):
    """A vectorised VecEnv replaying rows of an observation bank (reward 0, never done).

    :param bank: observations ``(m, obs_dim)``
    :param n_envs: number of envs
    :param observation_space: the eco-driving observation space
    """

    def __init__(self, bank: np.ndarray, n_envs: int, observation_space: spaces.Box) -> None:
        super().__init__(n_envs, observation_space, spaces.Box(-3.0, 3.0, (1,), np.float32))
        self.bank = bank.astype(np.float32)
        self.cursor = 0
        self._actions: np.ndarray | None = None

    def _next(self) -> np.ndarray:
        start = self.cursor
        self.cursor = (self.cursor + self.num_envs) % (len(self.bank) - self.num_envs)
        return self.bank[start : start + self.num_envs].copy()

    def reset(self) -> np.ndarray:
        return self._next()

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = actions

    def step_wait(self) -> Any:
        return (
            self._next(),
            np.zeros(self.num_envs, np.float32),
            np.zeros(self.num_envs, bool),
            [{} for _ in range(self.num_envs)],
        )

    def close(self) -> None:
        pass

    def get_attr(self, attr_name: str, indices: Any = None) -> list[Any]:
        return [getattr(self, attr_name)] * self.num_envs

    def set_attr(self, attr_name: str, value: Any, indices: Any = None) -> None:
        setattr(self, attr_name, value)

    def env_method(self, method_name: str, *args: Any, indices: Any = None, **kwargs: Any) -> list[Any]:
        return []

    def env_is_wrapped(self, wrapper_class: Any, indices: Any = None) -> list[bool]:
        return [False] * self.num_envs


class ReplayEnv(gym.Env):
    """One env replaying rows of an observation bank from an offset."""

    def __init__(self, bank: np.ndarray, offset: int, observation_space: spaces.Box) -> None:
        self.bank = bank.astype(np.float32)
        self.observation_space = observation_space
        self.action_space = spaces.Box(-3.0, 3.0, (1,), np.float32)
        self.cursor = offset % len(bank)

    def _next(self) -> np.ndarray:
        self.cursor = (self.cursor + 1) % len(self.bank)
        return self.bank[self.cursor]

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        return self._next(), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        return self._next(), 0.0, False, False, {}


# Timing ----------------------------------------------------------------------------------------------
def _time_steps(env: VecEnv, actions: np.ndarray, steps: int) -> float:
    """µs per ``env.step`` over ``steps`` steps (after a short warm-up)."""
    env.reset()
    for _ in range(5):
        env.step(actions)
    start = time.perf_counter()
    for _ in range(steps):
        env.step(actions)
    return (time.perf_counter() - start) / steps * 1e6


def mixer_rows(bank: np.ndarray, steps: int, repeats: int) -> list[dict[str, Any]]:
    from mrmel_sb3.ecodriving.observation import ObservationLayout
    from mrmel_sb3.experiments.factory import make_experts
    from mrmel_sb3.vec_env import MRMELVecEnv

    layout = ObservationLayout()
    space = layout.observation_space()
    rows = []
    for inner_kind in ("replay", "dummy"):
        for n in N_ENVS:
            for k, names in POOLS.items():

                def inner(n: int = n, kind: str = inner_kind) -> VecEnv:
                    if kind == "replay":
                        return ReplayVecEnv(bank, n, space)
                    return DummyVecEnv([lambda i=i: ReplayEnv(bank, 997 * i, space) for i in range(n)])

                plain = inner()
                wrapped = MRMELVecEnv(inner(), make_experts(names, layout), active_key=layout.index("active"))
                raw_actions = np.zeros((n, 1), np.float32)
                mix_actions = np.zeros((n, 1 + k), np.float32)
                mix_actions[:, 1 + (n % k)] = 1.0  # choose one expert (all are evaluated anyway)
                mix_actions[:, 0] = 0.05
                t_plain, t_mixed = [], []
                for _ in range(repeats):  # interleaved: the same machine load on both sides
                    t_plain.append(_time_steps(plain, raw_actions, steps))
                    t_mixed.append(_time_steps(wrapped, mix_actions, steps))
                inner_us, mixed_us = statistics.median(t_plain), statistics.median(t_mixed)
                rows.append(
                    {
                        "inner": inner_kind,
                        "n_envs": n,
                        "K": k,
                        "experts": "+".join(names),
                        "inner_us_per_step": round(inner_us, 2),
                        "mrmel_us_per_step": round(mixed_us, 2),
                        "overhead_us_per_step": round(mixed_us - inner_us, 2),
                        "overhead_us_per_env_step": round((mixed_us - inner_us) / n, 3),
                        "ratio_mrmel_over_inner": round(mixed_us / inner_us, 3),
                    }
                )
                print(
                    f"{inner_kind:6s} n_envs={n:4d} K={k}: inner {inner_us:9.1f} µs/step, "
                    f"MRMEL {mixed_us:9.1f} µs/step, overhead {mixed_us - inner_us:8.1f} µs "
                    f"({(mixed_us - inner_us) / n:6.2f} µs/env), ratio {mixed_us / inner_us:6.2f}"
                )
                plain.close()
                wrapped.close()
    return rows


def expert_rows(bank: np.ndarray, repeats: int) -> list[dict[str, Any]]:
    from mrmel_sb3.ecodriving.observation import ObservationLayout
    from mrmel_sb3.experiments.factory import make_experts

    layout = ObservationLayout()
    experts = make_experts(list(POOLS[5]), layout)
    rows = []
    for batch in (8, 64, 256, 1024):
        calls = max(20, 20_000 // batch)
        obs = [bank[(i * batch) % (len(bank) - batch) :][:batch] for i in range(16)]
        times: dict[str, list[float]] = {e.name: [] for e in experts}
        for _ in range(repeats):
            for expert in experts:  # interleaved across experts
                start = time.perf_counter()
                for c in range(calls):
                    expert.act(obs[c % 16])
                times[expert.name].append((time.perf_counter() - start) / (calls * batch) * 1e9)  # µs / 1000 slots
        for expert in experts:
            us = statistics.median(times[expert.name])
            rows.append(
                {
                    "expert": expert.name,
                    "batch": batch,
                    "us_per_1000_slots": round(us, 2),
                    "us_per_call": round(us * batch / 1000, 2),
                }
            )
            print(
                f"expert {expert.name:9s} batch {batch:5d}: {us:9.2f} µs per 1000 slots ({us * batch / 1000:7.2f} "
                "µs/call)"
            )
    return rows


def write(out: Path, mixer: list[dict[str, Any]], experts: list[dict[str, Any]], args: argparse.Namespace) -> None:
    out.mkdir(parents=True, exist_ok=True)
    with (out / "mixer_overhead.csv").open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(mixer[0]))
        writer.writeheader()
        writer.writerows(mixer)
    with (out / "expert_cost.csv").open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(experts[0]))
        writer.writeheader()
        writer.writerows(experts)
    lines = [
        "# Expert-mixer overhead per VecEnv step",
        "",
        f"`python benchmarks/mixer_overhead.py --steps {args.steps} --repeats {args.repeats}`; "
        f"Python {platform.python_version()}, {platform.machine()}, a shared 2-core machine. Medians of "
        f"{args.repeats} interleaved repetitions of {args.steps} steps; absolute times drift with the load, the "
        "ratios and differences are measured side by side.",
        "",
        "Inner `replay`: a vectorised numpy VecEnv replaying recorded eco-driving observations (its step is "
        "almost free, so the ratio is the mixer's cost at its most visible). Inner `dummy`: `DummyVecEnv` over "
        "single-env replays. The SUMO env itself costs milliseconds per step (see `ecodriving_speed.py`), "
        "so there the overhead is a small fraction.",
        "",
        "| inner | n_envs | K | inner µs/step | MRMEL µs/step | overhead µs/step | overhead µs/env-step | ratio |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for r in mixer:
        lines.append(
            f"| {r['inner']} | {r['n_envs']} | {r['K']} | {r['inner_us_per_step']} | {r['mrmel_us_per_step']} "
            f"| {r['overhead_us_per_step']} | {r['overhead_us_per_env_step']} | {r['ratio_mrmel_over_inner']} |"
        )
    lines += [
        "",
        "## Eco-driving experts: cost of `act`",
        "",
        "| expert | batch | µs per 1000 slots | µs per call |",
        "| --- | ---: | ---: | ---: |",
    ]
    for r in experts:
        lines.append(f"| {r['expert']} | {r['batch']} | {r['us_per_1000_slots']} | {r['us_per_call']} |")
    (out / "report.md").write_text("\n".join(lines) + "\n")
    print(f"wrote {out / 'mixer_overhead.csv'}, {out / 'expert_cost.csv'} and {out / 'report.md'}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=200, help="steps per timed repetition")
    parser.add_argument("--repeats", type=int, default=7, help="interleaved repetitions")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT)
    args = parser.parse_args(argv)
    warnings.filterwarnings("ignore", message=".*render_mode.*")
    bank = record_observations()
    active = bank[:, -1] > 0.5
    print(f"recorded {len(bank)} observations ({active.mean():.0%} active slots)")
    mixer = mixer_rows(bank, args.steps, args.repeats)
    experts = expert_rows(bank[active], args.repeats)
    write(args.out, mixer, experts, args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
