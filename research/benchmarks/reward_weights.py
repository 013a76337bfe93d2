"""Which reward weights rank fixed controllers as the paper's objective does? (a one-off derivation)

The eco-driving reward is linear in its weights, and fixed controllers drive the same trajectories
whatever the weights, so one episode per controller and task gives every weight's return: this script runs
the five controllers of ``tests/ecodriving/test_reward_ranking.py`` on its 8 real intersections (100 % AVs,
1000 s) once per emission model, records per completed vehicle the four reward terms (speed deficit,
grams of CO2, stop events, absolute acceleration; fleet sharing included, with the simulation's own random
draws), and then checks a grid of ``(w_emission, w_stop, w_accel)`` (``w_speed = 1``) for the ranking.

    python research/benchmarks/reward_weights.py --out research/benchmarks/results/reward_weights

Writes ``terms_<model>.json`` (per controller and task: return, objective, terms) and ``table.md``.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path[:0] = [str(ROOT), str(ROOT / "tests" / "ecodriving")]

import test_reward_ranking as ranking  # noqa: E402  (the test's tasks, controllers and episode)

from mrmel_sb3.ecodriving import simulation  # noqa: E402
from mrmel_sb3.ecodriving.experts import GLOSAExpert  # noqa: E402
from mrmel_sb3.ecodriving.observation import ObservationLayout  # noqa: E402
from mrmel_sb3.ecodriving.reward import RewardConfig  # noqa: E402
from mrmel_sb3.ecodriving.scenarios import ScenarioSet  # noqa: E402

ORDER = ("human-like", "glosa", "cruise60", "cruise30", "cruise15")
#: one weight at 1, the others 0, unit emission and scale: each call returns one term
UNITS = tuple(
    dict(w_speed=float(k == 0), w_emission=float(k == 1), w_stop=float(k == 2), w_accel=float(k == 3)) for k in range(4)
)
_COMPLETED: list[np.ndarray] = []
_original = simulation.SlotSimulation._rewards


def _recording_rewards(self: Any, stay: np.ndarray, left: np.ndarray, last_speed: np.ndarray, last_lane: Any):
    """The simulation's rewards, and beside them each term with the same random draws (state restored)."""
    real = self.reward_config
    if not hasattr(self, "_terms"):
        self._terms = np.zeros((self.n_slots, 4))
    state = self._rng.bit_generator.state
    columns = []
    for unit in UNITS:
        self._rng.bit_generator.state = state
        self.reward_config = dataclasses.replace(real, emission_unit=1.0, scale=1.0, **unit)
        columns.append(_original(self, stay, left, last_speed, last_lane))
    self._rng.bit_generator.state = state
    self.reward_config = real
    out = _original(self, stay, left, last_speed, last_lane)
    self._terms[np.concatenate([stay, left])] += np.stack(columns, axis=1)
    for k in left.tolist():
        _COMPLETED.append(self._terms[k].copy())
        self._terms[k] = 0.0
    return out


def measure(model: str) -> dict[str, list[dict[str, Any]]]:
    simulation.SlotSimulation._rewards = _recording_rewards
    tasks = ScenarioSet.from_intersectionzoo("salt-lake-city")
    seen: dict[str, Any] = {}
    for t in tasks:
        seen.setdefault(t.intersection_id, t)
    picked = [list(seen.values())[i] for i in np.linspace(0, len(seen) - 1, ranking.N_INTERSECTIONS).astype(int)]
    lay = ObservationLayout()
    controllers = {
        "human-like": None,
        "glosa": GLOSAExpert(lay).act,
        "cruise60": ranking.cruise(0.6, lay),
        "cruise30": ranking.cruise(0.3, lay),
        "cruise15": ranking.cruise(0.15, lay),
    }
    out: dict[str, list[dict[str, Any]]] = {}
    for name, controller in controllers.items():
        for task in picked:
            _COMPLETED.clear()
            ret, objective = ranking.run(task.replace(penetration=1.0), controller, RewardConfig(), model)
            row = {"task": str(task.intersection_id), "return": ret, "objective": objective,
                   "terms": np.mean(_COMPLETED, axis=0).tolist()}  # fmt: skip
            out.setdefault(name, []).append(row)
            print(model, name, row, flush=True)
    simulation.SlotSimulation._rewards = _original
    return out


def ranks(data: dict[str, list[dict[str, Any]]], weights: np.ndarray) -> tuple[bool, float]:
    """Whether the return (at ``weights``) orders the controllers as the objective does, and the smallest
    relative return gap between controllers adjacent in the objective's order."""
    terms = {c: np.mean([r["terms"] for r in data[c]], axis=0) for c in ORDER}
    objective = {c: np.mean([r["objective"] for r in data[c]]) for c in ORDER}
    ret = {c: float(terms[c] @ weights) for c in ORDER}
    by_objective = sorted(ORDER, key=lambda c: objective[c])
    gaps = [(ret[a] - ret[b]) / abs(ret[a]) for a, b in itertools.pairwise(by_objective)]
    return sorted(ORDER, key=lambda c: -ret[c]) == by_objective, min(gaps)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("research/benchmarks/results/reward_weights"))
    parser.add_argument("--reuse", action="store_true", help="read terms_<model>.json instead of measuring")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    data = {}
    for model in ("neuralmoves", "sumo"):
        path = args.out / f"terms_{model}.json"
        data[model] = json.loads(path.read_text()) if args.reuse else measure(model)
        path.write_text(json.dumps(data[model], indent=1))
    e0 = RewardConfig().emission_unit
    lines = ["| w_emission | w_stop | w_accel | NeuralMOVES: ranks / min gap | HBEFA4: ranks / min gap |",
             "| ---: | ---: | ---: | --- | --- |"]  # fmt: skip
    for w_e, w_s, w_a in itertools.product((30, 100, 200, 300, 500, 1000), (0, 15), (0, 10)):
        weights = np.array([1.0, w_e / e0, w_s, w_a])
        cells = [ranks(data[m], weights) for m in ("neuralmoves", "sumo")]
        lines.append(
            f"| {w_e} | {w_s} | {w_a} | "
            + " | ".join(f"{'yes' if ok else 'no'} / {gap:+.3f}" for ok, gap in cells)
            + " |"
        )
    (args.out / "table.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
