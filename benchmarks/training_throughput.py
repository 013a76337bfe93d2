"""Training throughput in AV decisions per second, learning included: MRMEL vs plain PPO on the same
``EcoDrivingVecEnv``, in the real training setup, and the learner's floating-point bound.

An AV decision is an active slot-step (the observation's ``active`` flag set): the unit of the training
budget (``train.av_decisions``). Decisions per second = the decisions of one ``learn`` chunk (one rollout
and its update, counted by :class:`mrmel_sb3.callbacks.ActiveDecisionBudget`) over the wall seconds of
that ``learn`` call (rollout with the SUMO workers stepping, plus the gradient updates; construction
excluded).

Defaults are the real training setup of the sweep: ``configs/mrmel.yaml`` (the paper's 4×256 tanh net,
10 epochs, 2 simulations × 128 slots, horizon 1000 s) with the sweep's overrides
(``env.n_train_scenarios=2000``, ``ppo.n_steps=256``, ``ppo.batch_size=4096``, ``ppo.learning_rate=3e-4``,
``ppo.gamma=0.995``, ``policy.log_std_init=-1.0``, ``policy.expert_prior=[0.6,0.1,0.1,0.1,0.1]``) and the
training's learner threads (``train.torch_threads``, 1). Three sides, each with its own env built from the
same scenarios and seed:

* ``mrmel``: ``factory.wrap_env`` + ``factory.make_model``, exactly what ``mrmel-sb3 train`` trains: MRMEL mixing
  in the VecEnv stack, ``MRMELPolicy`` with ``active_index`` (rollout inference on the occupied slots only);
* ``mrmel_all_slots``: the same model with the policy's ``active_index=None`` (rollout inference on every
  slot, as plain PPO does): ``mrmel_all_slots`` vs ``ppo`` is the cost of what MRMEL adds (mixer, MRMEL
  distribution), ``mrmel`` vs ``mrmel_all_slots`` the gain of occupied-slot inference;
* ``ppo``: plain ``PPO("MlpPolicy")`` over ``VecNormalize(norm_obs=False)`` with the same net,
  hyperparameters and ``ActiveAgentRolloutBuffer``.

After one warm-up chunk per side (one rollout: the simulations fill with vehicles, the first update
runs), ``learn`` is called in chunks of one rollout, interleaving the sides (the order rotated every
repetition) so that they run under the same machine load; ratios are medians of per-repetition ratios.
Each repetition also times ``(4096×256)@(256×256)`` float32 matmuls on the learner's thread count; the
bound is that GFLOP/s over the learner's FLOPs per decision (rollout forward of actor and critic, plus
``n_epochs`` × forward + backward ≈ 3 × forward in the update): the decisions per second if the learner
ran at matmul speed and SUMO cost nothing. A cProfile of one more chunk per side shows where the main
process spends its time (the SUMO work runs in the worker processes; ``step_wait`` is waiting for it).

Writes ``throughput.csv``, ``bound.csv``, ``profile.csv`` and ``report.md`` to
``benchmarks/results/training_throughput/``.

    python benchmarks/training_throughput.py                # about 2 minutes on 2 shared cores
    python benchmarks/training_throughput.py --repeats 2 --n-steps 64 --slots 32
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

SIDES: tuple[str, ...] = ("mrmel", "mrmel_all_slots", "ppo")
WHAT: dict[str, str] = {
    "mrmel": "`factory.wrap_env` + `factory.make_model` as `mrmel-sb3 train` trains it: MRMEL mixing (pool of five) "
    "in the VecEnv stack, `MRMELPolicy(active_index=...)`: rollout inference on the occupied slots only",
    "mrmel_all_slots": "the same, but the policy's `active_index=None`: rollout inference on every slot",
    "ppo": 'plain `PPO("MlpPolicy")` over `VecNormalize(norm_obs=False)`, same net, hyperparameters and '
    "`ActiveAgentRolloutBuffer`: inference on every slot, no mixing",
}

#: Functions whose cumulative main-process time the profile reports (label, file suffix, function name).
PROBES: tuple[tuple[str, str, str], ...] = (
    ("learn (total)", "stable_baselines3/common/on_policy_algorithm.py", "learn"),
    ("collect_rollouts", "stable_baselines3/common/on_policy_algorithm.py", "collect_rollouts"),
    ("  env.step (VecEnv stack)", "stable_baselines3/common/vec_env/base_vec_env.py", "step"),
    ("    EcoDrivingVecEnv.step_wait (waiting for SUMO)", "mrmel_sb3/ecodriving/vec_env.py", "step_wait"),
    (
        "    EcoDrivingVecEnv.step_async (send actions; inside the mixing for MRMEL)",
        "mrmel_sb3/ecodriving/vec_env.py",
        "step_async",
    ),
    ("    MRMELVecEnv.step_async (mixing)", "mrmel_sb3/vec_env.py", "step_async"),
    ("      ExpertMixer.combine (action arithmetic)", "mrmel_sb3/mixer.py", "combine"),
    ("      ExpertUsageStats.update (usage statistics)", "mrmel_sb3/vec_env.py", "update"),
    ("    ExpertMixer.evaluate (experts)", "mrmel_sb3/mixer.py", "evaluate"),
    ("  policy forward, SB3 (rollout)", "stable_baselines3/common/policies.py", "forward"),
    ("  MRMELPolicy.forward (rollout)", "mrmel_sb3/policies.py", "forward"),
    ("    MRMELPolicy._forward_all (networks)", "mrmel_sb3/policies.py", "_forward_all"),
    ("  ActiveDecisionBudget._on_step (counting)", "mrmel_sb3/callbacks.py", "_on_step"),
    ("train (gradient updates)", "stable_baselines3/ppo/ppo.py", "train"),
    ("  evaluate_actions (SB3)", "stable_baselines3/common/policies.py", "evaluate_actions"),
    ("  MRMELPolicy.evaluate_actions", "mrmel_sb3/policies.py", "evaluate_actions"),
    ("  backward", "torch/_tensor.py", "backward"),
    ("  optimizer step (Adam)", "torch/optim/adam.py", "step"),
    ("  ActiveAgentRolloutBuffer.get", "mrmel_sb3/buffers.py", "get"),
    ("MRMELDistribution.proba_distribution", "mrmel_sb3/distributions.py", "proba_distribution"),
    ("DiagGaussianDistribution.proba_distribution", "stable_baselines3/common/distributions.py", "proba_distribution"),
    ("torch Distribution.__init__ (argument validation)", "torch/distributions/distribution.py", "__init__"),
)
SUMO_ROW = "    EcoDrivingVecEnv.step_wait (waiting for SUMO)"
MATMUL = (4096, 256, 256)  # (m, k, n): a PPO minibatch through a 256-wide hidden layer


def overrides(args: argparse.Namespace) -> list[str]:
    """The sweep's overrides of ``configs/mrmel.yaml``, then the flags that shrink it."""
    out = [
        f"env.n_train_scenarios={args.n_train_scenarios}",
        f"env.n_sims={args.n_sims}",
        f"env.slots_per_sim={args.slots}",
        f"ppo.n_steps={args.n_steps}",
        f"ppo.batch_size={args.batch_size}",
        "ppo.learning_rate=3e-4",
        "ppo.gamma=0.995",
        "policy.log_std_init=-1.0",
        "policy.expert_prior=[0.6,0.1,0.1,0.1,0.1]",
    ]
    if args.n_epochs is not None:
        out.append(f"ppo.n_epochs={args.n_epochs}")
    if args.net_arch is not None:
        out.append(f"policy.net_arch={list(args.net_arch)}")
    if args.horizon is not None:
        out.append(f"env.horizon={args.horizon}")
    return out


def build(side: str, cfg: Any, train_set: Any) -> tuple[Any, Any]:
    """Raw env and model of one side (see ``SIDES``)."""
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import VecNormalize

    from mrmel_sb3.buffers import ActiveAgentRolloutBuffer
    from mrmel_sb3.experiments import factory

    raw = factory.make_env(cfg, factory.with_penetrations(train_set, cfg.env.penetration), seed=cfg.train.seed)
    if side in ("mrmel", "mrmel_all_slots"):
        model = factory.make_model(
            cfg, factory.wrap_env(cfg, raw), None, seed=cfg.train.seed, active_slots_only=side == "mrmel"
        )
        return raw, model
    env = VecNormalize(raw, norm_obs=False, norm_reward=cfg.ppo.normalize_reward, gamma=cfg.ppo.gamma)
    p, o = cfg.policy, cfg.ppo
    model = PPO(
        "MlpPolicy",
        env,
        learning_rate=o.learning_rate,
        n_steps=o.n_steps,
        batch_size=o.batch_size,
        n_epochs=o.n_epochs,
        gamma=o.gamma,
        gae_lambda=o.gae_lambda,
        clip_range=o.clip_range,
        ent_coef=o.ent_coef,
        vf_coef=o.vf_coef,
        max_grad_norm=o.max_grad_norm,
        rollout_buffer_class=ActiveAgentRolloutBuffer,
        rollout_buffer_kwargs={"active_index": raw.layout.index("active")},
        policy_kwargs={
            "net_arch": {"pi": list(p.net_arch), "vf": list(p.net_arch)},
            "activation_fn": factory.ACTIVATIONS[p.activation],
            "log_std_init": p.log_std_init,
        },
        seed=cfg.train.seed,
        device="cpu",
        verbose=0,
    )
    return raw, model


def callbacks(active_index: int) -> tuple[Any, dict[str, float]]:
    """Decision counter plus a clock of the rollout's end (splits rollout and update time)."""
    from stable_baselines3.common.callbacks import BaseCallback, CallbackList

    from mrmel_sb3.callbacks import ActiveDecisionBudget

    marks: dict[str, float] = {}

    class Clock(BaseCallback):
        def _on_rollout_start(self) -> None:
            marks["rollout_start"] = time.perf_counter()

        def _on_rollout_end(self) -> None:
            marks["rollout_end"] = time.perf_counter()

        def _on_step(self) -> bool:
            return True

    return CallbackList([ActiveDecisionBudget(None, active_index=active_index), Clock()]), marks


def chunk(model: Any, steps: int, active_index: int) -> dict[str, float]:
    """One ``learn`` call of one rollout + update; its seconds, rollout/update split and decisions."""
    callback, marks = callbacks(active_index)
    before_steps, before = model.num_timesteps, int(getattr(model, "av_decisions", 0))
    start = time.perf_counter()
    model.learn(steps, callback=callback, reset_num_timesteps=False, progress_bar=False)
    end = time.perf_counter()
    return {
        "seconds": end - start,
        "rollout_s": marks["rollout_end"] - start,
        "update_s": end - marks["rollout_end"],
        "timesteps": model.num_timesteps - before_steps,
        "decisions": model.av_decisions - before,
    }


def profile_chunk(model: Any, steps: int, active_index: int) -> dict[str, float]:
    callback, _ = callbacks(active_index)
    profiler = cProfile.Profile()
    profiler.enable()
    model.learn(steps, callback=callback, reset_num_timesteps=False, progress_bar=False)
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


def matmul_gflops(reps: int) -> float:
    """float32 ``(m×k)@(k×n)`` GFLOP/s on the current torch thread count."""
    import torch

    m, k, n = MATMUL
    a, b, c = torch.randn(m, k), torch.randn(k, n), torch.empty(m, n)
    torch.mm(a, b, out=c)
    start = time.perf_counter()
    for _ in range(reps):
        torch.mm(a, b, out=c)
    return 2.0 * m * k * n * reps / (time.perf_counter() - start) / 1e9


def forward_flops(policy: Any) -> tuple[int, list[str]]:
    """FLOPs of one row through actor and critic (2·in·out per linear layer, heads included) and the layers."""
    from torch import nn

    layers = [(name, mod) for name, mod in policy.named_modules() if isinstance(mod, nn.Linear)]
    return sum(2 * m.in_features * m.out_features for _, m in layers), [
        f"{name} {m.in_features}→{m.out_features}" for name, m in layers
    ]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=8, help="interleaved repetitions (one rollout per side)")
    parser.add_argument("--n-sims", type=int, default=2)
    parser.add_argument("--slots", type=int, default=128, help="AV slots per simulation")
    parser.add_argument("--n-steps", type=int, default=256, help="rollout steps per slot")
    parser.add_argument("--batch-size", type=int, default=4096)
    parser.add_argument("--n-epochs", type=int, default=None, help="default: the config's (10)")
    parser.add_argument("--net-arch", type=int, nargs="+", default=None, help="default: the config's (4×256)")
    parser.add_argument("--horizon", type=float, default=None, help="default: the config's (1000 s)")
    parser.add_argument("--n-train-scenarios", type=int, default=2000)
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default train.torch_threads)")
    parser.add_argument("--matmul-reps", type=int, default=20, help="matmuls per GFLOP/s measurement")
    parser.add_argument("--temp-cache", action="store_true", help="build the scenarios in a fresh cache")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT)
    args = parser.parse_args(argv)

    import torch

    from mrmel_sb3.experiments import factory
    from mrmel_sb3.experiments.config import load_config

    if args.temp_cache:
        os.environ["MRMEL_SB3_CACHE"] = tempfile.mkdtemp(prefix="mrmel-sb3-bench-cache-")
    cfg = load_config(CONFIG, overrides(args))
    threads = args.threads if args.threads is not None else cfg.train.torch_threads
    torch.set_num_threads(threads)  # as mrmel_sb3.experiments.train does
    train_set, _, _ = factory.scenario_sets(cfg.env)
    rollout = cfg.ppo.n_steps * cfg.env.n_sims * cfg.env.slots_per_sim
    wall = time.perf_counter()
    sides = {s: build(s, cfg, train_set) for s in SIDES}
    active_index = sides["mrmel"][0].layout.index("active")
    gflops: list[float] = [matmul_gflops(args.matmul_reps)]
    try:
        for side in SIDES:  # warm-up: the first rollout fills the simulations with vehicles, first update
            c = chunk(sides[side][1], rollout, active_index)
            print(f"warm-up {side:15s}: {c['decisions']} decisions in {c['seconds']:6.2f} s", flush=True)
        rows: list[dict[str, Any]] = []
        for rep in range(args.repeats):
            order = SIDES[rep % len(SIDES) :] + SIDES[: rep % len(SIDES)]
            for side in order:
                c = chunk(sides[side][1], rollout, active_index)
                rows.append(
                    {
                        "repeat": rep,
                        "method": side,
                        "timesteps": c["timesteps"],
                        "decisions": c["decisions"],
                        "seconds": round(c["seconds"], 3),
                        "rollout_s": round(c["rollout_s"], 3),
                        "update_s": round(c["update_s"], 3),
                        "decisions_per_s": round(c["decisions"] / c["seconds"], 1),
                        "active_fraction": round(c["decisions"] / c["timesteps"], 4),
                    }
                )
                print(
                    f"repeat {rep} {side:15s}: {c['decisions']:6d} decisions in {c['seconds']:6.2f} s "
                    f"(rollout {c['rollout_s']:5.2f}, update {c['update_s']:5.2f}) = "
                    f"{c['decisions'] / c['seconds']:7.1f} decisions/s, active {c['decisions'] / c['timesteps']:.1%}",
                    flush=True,
                )
            gflops.append(matmul_gflops(args.matmul_reps))
        profiles = {s: profile_chunk(sides[s][1], rollout, active_index) for s in SIDES}
    finally:
        for raw, _ in sides.values():
            raw.close()
    wall = time.perf_counter() - wall

    rate = {s: statistics.median(r["decisions_per_s"] for r in rows if r["method"] == s) for s in SIDES}
    by_rep = [{r["method"]: r["decisions_per_s"] for r in rows if r["repeat"] == rep} for rep in range(args.repeats)]
    pairs = {
        "mrmel/ppo": ("mrmel", "ppo"),
        "mrmel_all_slots/ppo": ("mrmel_all_slots", "ppo"),
        "mrmel/mrmel_all_slots": ("mrmel", "mrmel_all_slots"),
    }
    ratios = {k: [b[a] / b[c] for b in by_rep] for k, (a, c) in pairs.items()}
    secs = [{r["method"]: r["seconds"] for r in rows if r["repeat"] == rep} for rep in range(args.repeats)]
    ratios["slot-steps/s mrmel/ppo"] = [b["ppo"] / b["mrmel"] for b in secs]  # same slot-steps per chunk

    fwd = {s: forward_flops(sides[s][1].policy) for s in SIDES}
    n_epochs = cfg.ppo.n_epochs
    per_decision = {s: fwd[s][0] * (1 + 3 * n_epochs) for s in SIDES}
    gf = statistics.median(gflops)
    bound = {s: gf * 1e9 / per_decision[s] for s in SIDES}
    sumo = {s: profiles[s][SUMO_ROW] / profiles[s]["learn (total)"] for s in SIDES}
    bound_rows = {
        "matmul": f"({MATMUL[0]}x{MATMUL[1]})@({MATMUL[1]}x{MATMUL[2]}) float32, {threads} thread(s)",
        "matmul_gflops_median": round(gf, 2),
        "matmul_gflops_all": " ".join(f"{g:.1f}" for g in gflops),
        "n_epochs": n_epochs,
    }
    for s in SIDES:
        bound_rows[f"{s}_forward_flops_per_row"] = fwd[s][0]
        bound_rows[f"{s}_flops_per_decision"] = per_decision[s]
        bound_rows[f"{s}_bound_decisions_per_s"] = round(bound[s], 1)
        bound_rows[f"{s}_fraction_of_bound"] = round(rate[s] / bound[s], 4)
        bound_rows[f"{s}_sumo_wait_fraction"] = round(sumo[s], 4)

    print("\nAV decisions/s (median, learning included): " + ", ".join(f"{s} {rate[s]:.1f}" for s in SIDES))
    for k, v in ratios.items():
        print(f"ratio {k}: {statistics.median(v):.3f} (per repetition {', '.join(f'{r:.3f}' for r in v)})")
    print(f"matmul {gf:.1f} GFLOP/s (median of {len(gflops)}: {bound_rows['matmul_gflops_all']})")
    for s in SIDES:
        print(
            f"{s:15s}: {fwd[s][0] / 1e6:.3f} MFLOP forward/row, {per_decision[s] / 1e6:.2f} MFLOP/decision, "
            f"bound {bound[s]:.0f} decisions/s, measured {rate[s] / bound[s]:.1%} of it; "
            f"waiting for SUMO {sumo[s]:.0%} of learn (profile)"
        )
    print("\nmain-process profile of one chunk (cumulative s):")
    for label, _, _ in PROBES:
        print(f"  {label:72s} " + "  ".join(f"{s} {profiles[s][label]:7.3f}" for s in SIDES))
    print(f"wall time {wall:.0f} s (from building the envs)")
    write(args, cfg, threads, rollout, rows, rate, ratios, profiles, fwd, per_decision, bound, sumo, bound_rows, wall)
    return 0


def write(
    args: argparse.Namespace,
    cfg: Any,
    threads: int,
    rollout: int,
    rows: list[dict[str, Any]],
    rate: dict[str, float],
    ratios: dict[str, list[float]],
    profiles: dict[str, dict[str, float]],
    fwd: dict[str, tuple[int, list[str]]],
    per_decision: dict[str, int],
    bound: dict[str, float],
    sumo: dict[str, float],
    bound_rows: dict[str, Any],
    wall: float,
) -> None:
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    with (out / "throughput.csv").open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    with (out / "bound.csv").open("w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["what", "value"])
        writer.writerows(bound_rows.items())
    with (out / "profile.csv").open("w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["what", *(f"{s}_cum_s" for s in SIDES)])
        for label, _, _ in PROBES:
            writer.writerow([label.strip(), *(round(profiles[s][label], 4) for s in SIDES)])
    argv = " ".join(sys.argv[1:])
    med = {k: statistics.median(v) for k, v in ratios.items()}
    per_rep = {k: ", ".join(f"{r:.3f}" for r in v) for k, v in ratios.items()}
    n_epochs = cfg.ppo.n_epochs
    lines = [
        "# Training throughput: AV decisions per second (learning included), MRMEL vs plain PPO",
        "",
        f"`python benchmarks/training_throughput.py {argv}` ({wall:.0f} s); Python {platform.python_version()}, "
        f"torch {__import__('torch').__version__} CPU, {threads} learner thread(s), a shared 2-core machine "
        "(the SUMO workers and the learner share the cores with other jobs, here other training runs).",
        "",
        f"Setup (the sweep's): `configs/mrmel.yaml` + n_train_scenarios {cfg.env.n_train_scenarios}, "
        f"{cfg.env.n_sims} simulations × {cfg.env.slots_per_sim} slots, horizon {cfg.env.horizon:g} s, n_steps "
        f"{cfg.ppo.n_steps} (rollout {rollout} slot-steps), batch {cfg.ppo.batch_size}, {n_epochs} epochs, lr "
        f"{cfg.ppo.learning_rate:g}, gamma {cfg.ppo.gamma:g}, net_arch {list(cfg.policy.net_arch)} "
        f"{cfg.policy.activation}, log_std_init {cfg.policy.log_std_init:g}, expert prior "
        f"{cfg.policy.expert_prior}. Same scenarios and seed on every side. {args.repeats} interleaved "
        "repetitions of one rollout + update per side (order rotated), after one warm-up rollout per side. "
        "An AV decision is an active slot-step (`ActiveDecisionBudget`); decisions/s = the chunk's decisions "
        "over the wall time of its `learn` call (rollout with SUMO stepping + update).",
        "",
        "| side | what it is |",
        "| --- | --- |",
        *(f"| {s} | {WHAT[s]} |" for s in SIDES),
        "",
        "| | " + " | ".join(SIDES) + " |",
        "| --- | " + " | ".join("---:" for _ in SIDES) + " |",
        "| AV decisions/s (median) | " + " | ".join(f"{rate[s]:.1f}" for s in SIDES) + " |",
        *(
            f"| {label} (median) | "
            + " | ".join(f"{statistics.median(r[key] for r in rows if r['method'] == s):.3f}" for s in SIDES)
            + " |"
            for label, key in (
                ("rollout s", "rollout_s"),
                ("update s", "update_s"),
                ("active fraction", "active_fraction"),
            )
        ),
        "| waiting for SUMO, share of `learn` (profile) | " + " | ".join(f"{sumo[s]:.1%}" for s in SIDES) + " |",
        "| fraction of the learner's FLOP bound | " + " | ".join(f"{rate[s] / bound[s]:.1%}" for s in SIDES) + " |",
        "",
        f"**MRMEL/PPO: {med['mrmel/ppo']:.3f}** (median of the per-repetition ratios {per_rep['mrmel/ppo']}).",
        f"mrmel_all_slots/PPO (what MRMEL's mixing and distribution cost, same inference work): "
        f"{med['mrmel_all_slots/ppo']:.3f} ({per_rep['mrmel_all_slots/ppo']}).",
        f"mrmel/mrmel_all_slots (gain of inference on the occupied slots only): "
        f"{med['mrmel/mrmel_all_slots']:.3f} ({per_rep['mrmel/mrmel_all_slots']}).",
        "",
        "The sides' policies drive differently, so their simulations hold different numbers of AVs (active "
        "fraction above): a side with more occupied slots spreads the per-step costs (SUMO, inference on every "
        "slot) over more decisions. Per rollout of equal slot-steps, MRMEL/PPO slot-steps/s is "
        f"{med['slot-steps/s mrmel/ppo']:.3f} ({per_rep['slot-steps/s mrmel/ppo']}).",
        "",
        "## The learner's floating-point bound",
        "",
        f"Matmul speed of this machine in the same run: {bound_rows['matmul']}, "
        f"**{bound_rows['matmul_gflops_median']:.1f} GFLOP/s** (median of one measurement per repetition and one "
        f"before: {bound_rows['matmul_gflops_all']}).",
        "",
        "FLOPs per AV decision = forward of actor and critic for one row (2·in·out per linear layer: "
        + "; ".join(fwd["mrmel"][1])
        + f") × (1 rollout inference + {n_epochs} epochs × 3 (forward + backward)); every decision is one "
        "training sample.",
        "",
        "| | " + " | ".join(SIDES) + " |",
        "| --- | " + " | ".join("---:" for _ in SIDES) + " |",
        "| forward FLOPs per row | " + " | ".join(f"{fwd[s][0]:,}" for s in SIDES) + " |",
        "| FLOPs per decision | " + " | ".join(f"{per_decision[s]:,}" for s in SIDES) + " |",
        "| bound: decisions/s at matmul speed, SUMO excluded | " + " | ".join(f"{bound[s]:.0f}" for s in SIDES) + " |",
        "| measured decisions/s | " + " | ".join(f"{rate[s]:.1f}" for s in SIDES) + " |",
        "| measured / bound | " + " | ".join(f"{rate[s] / bound[s]:.1%}" for s in SIDES) + " |",
        "",
        "The bound counts the FLOPs the learner needs; the sides that run inference on every slot execute "
        "more (rollout forward on all slots, i.e. 1 / active fraction rows per decision).",
        "",
        "## Per repetition",
        "",
        "| repeat | side | timesteps | decisions | seconds | rollout s | update s | decisions/s | active fraction |",
        "| ---: | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for r in rows:
        lines.append(
            f"| {r['repeat']} | {r['method']} | {r['timesteps']} | {r['decisions']} | {r['seconds']} "
            f"| {r['rollout_s']} | {r['update_s']} | {r['decisions_per_s']} | {r['active_fraction']} |"
        )
    lines += [
        "",
        "## Where the main process spends its time (cProfile of one more chunk per side, cumulative seconds)",
        "",
        "| what | " + " | ".join(SIDES) + " |",
        "| --- | " + " | ".join("---:" for _ in SIDES) + " |",
    ]
    for label, _, _ in PROBES:
        lines.append(f"| {label.strip()} | " + " | ".join(f"{profiles[s][label]:.3f}" for s in SIDES) + " |")
    (out / "report.md").write_text("\n".join(lines) + "\n")
    print(f"wrote {out / 'throughput.csv'}, {out / 'bound.csv'}, {out / 'profile.csv'} and {out / 'report.md'}")


if __name__ == "__main__":
    sys.exit(main())
