"""Training throughput: MRMEL (``PPO(MRMELPolicy)`` over ``MRMELVecEnv``, the pool of five) vs plain
``PPO("MlpPolicy")`` on the same ``EcoDrivingVecEnv``.

Both sides get the same scenarios, seed, budget, ``net_arch``, PPO hyperparameters, reward
normalisation (``VecNormalize(norm_obs=False)``) and ``ActiveAgentRolloutBuffer``. They differ only in
what MRMEL adds: the expert mixer in the VecEnv stack and the MRMEL distribution in the policy. Both
models and envs are built once; then ``learn`` is called in chunks of one rollout, alternating the two
(interleaved repetitions under the same machine load, the order swapped every repetition). Steps/s
is timesteps over the wall time of ``learn`` (env stepping in the SUMO workers included; construction
excluded). Prints the steps/s of each, their ratio MRMEL/PPO and, from a cProfile of one chunk of each,
where the main process spends its time (the SUMO work runs in the worker processes).

Writes ``throughput.csv``, ``profile.csv`` and ``report.md`` to ``benchmarks/results/training_throughput/``.

    python benchmarks/training_throughput.py                # about 3 minutes on 2 cores
    python benchmarks/training_throughput.py --repeats 5 --n-steps 64
"""

from __future__ import annotations

import argparse
import cProfile
import csv
import os
import platform
import pstats
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

DEFAULT_OUT = Path(__file__).resolve().parent / "results" / "training_throughput"
CONFIG = Path(__file__).resolve().parents[1] / "configs" / "mrmel.yaml"

#: Functions whose cumulative main-process time the profile reports (file suffix, function name).
PROBES: tuple[tuple[str, str, str], ...] = (
    ("learn (total)", "stable_baselines3/common/on_policy_algorithm.py", "learn"),
    ("collect_rollouts", "stable_baselines3/common/on_policy_algorithm.py", "collect_rollouts"),
    ("  env.step (VecEnv stack)", "stable_baselines3/common/vec_env/base_vec_env.py", "step"),
    ("    EcoDrivingVecEnv.step_wait (waiting for SUMO)", "mrmel_sb3/ecodriving/vec_env.py", "step_wait"),
    ("    MRMELVecEnv.step_async (mixing)", "mrmel_sb3/vec_env.py", "step_async"),
    ("      ExpertMixer.combine (action arithmetic)", "mrmel_sb3/mixer.py", "combine"),
    ("      ExpertUsageStats.update (usage statistics)", "mrmel_sb3/vec_env.py", "update"),
    ("      EcoDrivingVecEnv.step_async (send actions)", "mrmel_sb3/ecodriving/vec_env.py", "step_async"),
    ("    ExpertMixer.evaluate (experts)", "mrmel_sb3/mixer.py", "evaluate"),
    ("  policy forward (rollout)", "stable_baselines3/common/policies.py", "forward"),
    ("  MRMELPolicy.forward (rollout)", "mrmel_sb3/policies.py", "forward"),
    ("train (gradient updates)", "stable_baselines3/ppo/ppo.py", "train"),
    ("  evaluate_actions (SB3)", "stable_baselines3/common/policies.py", "evaluate_actions"),
    ("  MRMELPolicy.evaluate_actions", "mrmel_sb3/policies.py", "evaluate_actions"),
    ("  backward", "torch/_tensor.py", "backward"),
    ("MRMELDistribution.proba_distribution", "mrmel_sb3/distributions.py", "proba_distribution"),
    ("DiagGaussianDistribution.proba_distribution", "stable_baselines3/common/distributions.py", "proba_distribution"),
    ("torch Distribution.__init__ (argument validation)", "torch/distributions/distribution.py", "__init__"),
    ("torch Categorical.__init__", "torch/distributions/categorical.py", "__init__"),
    ("torch Normal.__init__", "torch/distributions/normal.py", "__init__"),
    ("ActiveAgentRolloutBuffer.get", "mrmel_sb3/buffers.py", "get"),
)


def tiny_overrides(args: argparse.Namespace) -> list[str]:
    return [
        f"env.horizon={args.horizon}",
        "env.n_train_scenarios=4",
        "env.n_test_scenarios=2",
        f"env.n_sims={args.n_sims}",
        f"env.slots_per_sim={args.slots}",
        f"ppo.n_steps={args.n_steps}",
        f"ppo.batch_size={args.batch_size}",
        f"ppo.n_epochs={args.n_epochs}",
        f"policy.net_arch={list(args.net_arch)}",
    ]


def build(method: str, cfg: Any, train_set: Any) -> tuple[Any, Any]:
    """Env stack and model of one side (``mrmel`` or ``ppo``)."""
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import VecNormalize

    from mrmel_sb3.buffers import ActiveAgentRolloutBuffer
    from mrmel_sb3.experiments import factory

    raw = factory.make_env(cfg, factory.with_penetrations(train_set, cfg.env.penetration), seed=cfg.train.seed)
    if method == "mrmel":
        env = factory.wrap_env(cfg, raw)
        return raw, factory.make_model(cfg, env, None, seed=cfg.train.seed)
    env = VecNormalize(raw, norm_obs=False, norm_reward=cfg.ppo.normalize_reward, gamma=cfg.ppo.gamma)
    p, o = cfg.policy, cfg.ppo
    model = PPO("MlpPolicy", env, learning_rate=o.learning_rate, n_steps=o.n_steps, batch_size=o.batch_size,
                n_epochs=o.n_epochs, gamma=o.gamma, gae_lambda=o.gae_lambda, clip_range=o.clip_range,
                ent_coef=o.ent_coef, vf_coef=o.vf_coef, max_grad_norm=o.max_grad_norm,
                rollout_buffer_class=ActiveAgentRolloutBuffer,
                rollout_buffer_kwargs={"active_index": raw.layout.index("active")},
                policy_kwargs={"net_arch": {"pi": list(p.net_arch), "vf": list(p.net_arch)},
                               "activation_fn": factory.ACTIVATIONS[p.activation], "log_std_init": p.log_std_init},
                seed=cfg.train.seed, device="cpu", verbose=0)  # fmt: skip
    return raw, model


def chunk(model: Any, steps: int) -> tuple[float, int, float]:
    """One ``learn`` call; returns (seconds, timesteps done, active fraction of the last rollout)."""
    before = model.num_timesteps
    start = time.perf_counter()
    model.learn(steps, reset_num_timesteps=False, progress_bar=False)
    elapsed = time.perf_counter() - start
    active = float(getattr(model.rollout_buffer, "active_fraction", float("nan")))
    return elapsed, model.num_timesteps - before, active


def profile_chunk(model: Any, steps: int) -> dict[str, float]:
    profiler = cProfile.Profile()
    profiler.enable()
    model.learn(steps, reset_num_timesteps=False, progress_bar=False)
    profiler.disable()
    stats = pstats.Stats(profiler).stats  # type: ignore[attr-defined]
    out: dict[str, float] = {}
    for label, suffix, name in PROBES:
        total = 0.0
        for (filename, _, func), (_, _, _, cumtime, _) in stats.items():
            if func == name and filename.replace(os.sep, "/").endswith(suffix):
                total += cumtime
        out[label] = total
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=4, help="interleaved repetitions (one rollout each)")
    parser.add_argument("--n-sims", type=int, default=2)
    parser.add_argument("--slots", type=int, default=16)
    parser.add_argument("--n-steps", type=int, default=64)
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--n-epochs", type=int, default=4)
    parser.add_argument("--net-arch", type=int, nargs="+", default=[64, 64])
    parser.add_argument("--horizon", type=float, default=150.0)
    parser.add_argument("--threads", type=int, default=1, help="torch threads of the main process")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT)
    args = parser.parse_args(argv)

    import torch

    from mrmel_sb3.experiments import factory
    from mrmel_sb3.experiments.config import load_config

    torch.set_num_threads(args.threads)
    os.environ.setdefault("MRMEL_SB3_CACHE", tempfile.mkdtemp(prefix="mrmel-sb3-bench-cache-"))
    cfg = load_config(CONFIG, tiny_overrides(args))
    train_set, _, _ = factory.scenario_sets(cfg.env)
    rollout = cfg.ppo.n_steps * cfg.env.n_sims * cfg.env.slots_per_sim
    sides = {m: build(m, cfg, train_set) for m in ("mrmel", "ppo")}
    try:
        for model in (m for _, m in sides.values()):  # warm-up: first episode builds, first update
            chunk(model, rollout)
        rows: list[dict[str, Any]] = []
        for rep in range(args.repeats):
            order = ("mrmel", "ppo") if rep % 2 == 0 else ("ppo", "mrmel")
            for method in order:
                seconds, steps, active = chunk(sides[method][1], rollout)
                rows.append({"repeat": rep, "method": method, "timesteps": steps, "seconds": round(seconds, 3),
                             "steps_per_s": round(steps / seconds, 1), "active_fraction": round(active, 3)})  # fmt: skip
                print(f"repeat {rep} {method:5s}: {steps} steps in {seconds:6.2f} s = {steps / seconds:7.1f} steps/s "
                      f"(active {active:.0%})")  # fmt: skip
        profiles = {m: profile_chunk(sides[m][1], rollout) for m in ("mrmel", "ppo")}
    finally:
        for raw, _ in sides.values():
            raw.close()

    rate = {m: statistics.median(r["steps_per_s"] for r in rows if r["method"] == m) for m in ("mrmel", "ppo")}
    pair_ratios = []
    for rep in range(args.repeats):
        by = {r["method"]: r["steps_per_s"] for r in rows if r["repeat"] == rep}
        pair_ratios.append(by["mrmel"] / by["ppo"])
    ratio = statistics.median(pair_ratios)
    print(f"\nsteps/s (median): MRMEL {rate['mrmel']:.1f}, PPO {rate['ppo']:.1f}; "
          f"ratio MRMEL/PPO {ratio:.3f} (per repetition {', '.join(f'{r:.3f}' for r in pair_ratios)})")  # fmt: skip
    print("\nmain-process profile of one chunk (cumulative s):")
    for label, _, _ in PROBES:
        print(f"  {label:55s} MRMEL {profiles['mrmel'][label]:7.3f}   PPO {profiles['ppo'][label]:7.3f}")
    write(args, cfg, rollout, rows, rate, pair_ratios, ratio, profiles)
    return 0


def write(args: argparse.Namespace, cfg: Any, rollout: int, rows: list[dict[str, Any]], rate: dict[str, float],
          pair_ratios: list[float], ratio: float, profiles: dict[str, dict[str, float]]) -> None:  # fmt: skip
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    with (out / "throughput.csv").open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    with (out / "profile.csv").open("w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["what", "mrmel_cum_s", "ppo_cum_s"])
        for label, _, _ in PROBES:
            writer.writerow([label.strip(), round(profiles["mrmel"][label], 4), round(profiles["ppo"][label], 4)])
    argv = " ".join(sys.argv[1:])
    lines = [
        "# Training throughput: MRMEL vs plain PPO on the eco-driving env",
        "",
        f"`python benchmarks/training_throughput.py {argv}`; Python {platform.python_version()}, torch "
        f"{__import__('torch').__version__} CPU ({args.threads} thread), a shared 2-core machine (the SUMO "
        "workers and the learner share the cores with other jobs).",
        "",
        f"Setup: {cfg.env.n_sims} simulations × {cfg.env.slots_per_sim} slots, horizon {cfg.env.horizon:g} s, "
        f"n_steps {cfg.ppo.n_steps} (rollout {rollout} steps), batch {cfg.ppo.batch_size}, {cfg.ppo.n_epochs} "
        f"epochs, net_arch {list(cfg.policy.net_arch)}, `ActiveAgentRolloutBuffer` and `VecNormalize(norm_obs=False)` "
        f"on both sides, same scenarios and seed. {args.repeats} interleaved repetitions of one rollout + update "
        "each, after one warm-up rollout per side.",
        "",
        "| | MRMEL | PPO |",
        "| --- | ---: | ---: |",
        f"| steps/s (median) | {rate['mrmel']:.1f} | {rate['ppo']:.1f} |",
        "",
        f"**Ratio MRMEL/PPO: {ratio:.3f}** (median of the per-repetition ratios "
        f"{', '.join(f'{r:.3f}' for r in pair_ratios)}).",
        "",
        "| repeat | method | timesteps | seconds | steps/s | active fraction |",
        "| ---: | --- | ---: | ---: | ---: | ---: |",
    ]
    for r in rows:
        lines.append(f"| {r['repeat']} | {r['method']} | {r['timesteps']} | {r['seconds']} | {r['steps_per_s']} "
                     f"| {r['active_fraction']} |")  # fmt: skip
    lines += [
        "",
        "## Where the main process spends its time (cProfile of one chunk each, cumulative seconds)",
        "",
        "| what | MRMEL | PPO |",
        "| --- | ---: | ---: |",
    ]
    for label, _, _ in PROBES:
        lines.append(f"| {label.strip()} | {profiles['mrmel'][label]:.3f} | {profiles['ppo'][label]:.3f} |")
    (out / "report.md").write_text("\n".join(lines) + "\n")
    print(f"wrote {out / 'throughput.csv'}, {out / 'profile.csv'} and {out / 'report.md'}")


if __name__ == "__main__":
    sys.exit(main())
