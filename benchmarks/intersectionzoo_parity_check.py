"""Check of the probe: ``IZMetricProbe`` run on IntersectionZoo's own simulation against IZ's own series.

Runs under the IZ checkout's venv python (like ``intersectionzoo_parity_runner.py``): one episode of IZ's
env stepped with no action, with the probe of ``intersectionzoo_parity.py`` reading the same SUMO (IZ's
TraCI connection) after every step and each vehicle's MOVES type taken from its IZ id. Prints whether the
vehicle sets are the same and the four metrics of both. Usage::

    <izoo>/venv/bin/python benchmarks/intersectionzoo_parity_check.py --izoo <izoo> --task 1_B --seed 0
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
from pathlib import Path
from typing import Any

import numpy as np

HERE = Path(__file__).resolve().parent
WEIGHTS = HERE.parent / "mrmel_sb3" / "ecodriving" / "data" / "neuralmoves" / "neuralmoves.npz"


class Weights:
    """The packaged NeuralMOVES networks, read with numpy only (the IZ venv has no mrmel_sb3)."""

    def __init__(self) -> None:
        with np.load(WEIGHTS) as d:
            self.keys = [(str(f), int(y), int(t)) for f, y, t in zip(d["fuel"], d["model_year"], d["source_type"])]
            self.w1, self.b1, self.w2, self.b2 = (
                d[k].astype(np.float64) for k in ("layer1_weight", "layer1_bias", "layer2_weight", "layer2_bias")
            )

    def index(self, fuel: str, year: int, source: int) -> int:
        """:param fuel: fuel :param year: model year :param source: MOVES source type"""
        return self.keys.index((fuel, year, source))

    def rate(self, i: int, x: np.ndarray) -> np.ndarray:
        """:param i: network :param x: inputs ``(n, 5)``"""
        return np.tanh(x @ self.w1[i].T + self.b1[i]) @ self.w2[i] + self.b2[i]


def _load(name: str) -> Any:
    spec = importlib.util.spec_from_file_location(name, HERE / f"{name}.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--izoo", required=True, type=Path)
    parser.add_argument("--task", default="1_B")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--condition", default="all_human", choices=["all_human", "av_sumo"])
    args = parser.parse_args()
    izoo = args.izoo.resolve()
    par = _load("intersectionzoo_parity")
    runner = _load("intersectionzoo_parity_runner")
    runner._setup(izoo)
    from env.config import IntersectionZooEnvConfig
    from env.environment import IntersectionZooEnv
    from sumo.constants import REGULAR

    class Probe(par.IZMetricProbe):  # type: ignore[name-defined,misc]
        def moves_key(self, sim: Any, vid: str, type_id: str) -> tuple[str, tuple[str, int, int] | None]:
            emission_type = vid.split("_")[1]  # IZ's trip id: <driver>_<type>.<fuel>.<age>_...
            source, fuel, age = emission_type.split(".")
            self.moves_kind = "own"
            return emission_type, (fuel, 2019 - min(int(age), 10), int(source))

    work = izoo / "wd" / "check"
    work.mkdir(parents=True, exist_ok=True)
    config = IntersectionZooEnvConfig(
        task_context=runner._task_context(args.task, runner.CONDITIONS[args.condition]),
        working_dir=work,
        logging=False,
        moves_emissions_models=["68_46"],
        moves_emissions_models_conditions=[REGULAR],
        simulation_duration=1000,
    )
    env = IntersectionZooEnv({"intersectionzoo_env_config": config})
    env.reset(seed=args.seed)
    probe = Probe(weights=Weights(), sumo=env.traci)
    probe(None)  # t = 25.5 s, IZ's last warm-up step
    while True:
        _, _, terminated, _, _ = env.step({})
        probe(None)
        if terminated["__all__"]:
            break
    series = env._filtered_metrics()
    key = f"approach_emission_68_46_{REGULAR}"
    iz = {
        "throughput": len(series),
        "time_in_control_region": np.mean([len(s["speed"]) * 0.5 for s in series.values()]),
        "stopped_time": np.mean([sum(v < 1 for v in s["speed"]) * 0.5 for s in series.values()]),
        "co2_approach_per_vehicle": np.mean([sum(s[key]) for s in series.values()]),
    }
    mine = probe.result()
    env.close()
    done = {v for v in probe.arrived if v not in probe.warm}
    print(f"{args.task} seed {args.seed} {args.condition}: same vehicle set {done == set(series)} "
          f"({len(done)} / {len(series)}), warm-up excluded {len(probe.warm)}")  # fmt: skip
    for m, value in iz.items():
        print(f"  {m}: probe {mine[m]:.6f}, IZ {float(value):.6f}")


if __name__ == "__main__":
    sys.exit(main())
