"""Soak test: many sim episodes with fresh SUMO starts in one process; does memory leak?

One :class:`~mrmel_sb3.ecodriving.simulation.SlotSimulation` runs in this process (libsumo) for
``--episodes`` short sim episodes (``--horizon`` s each, warm-up included), drawing from a mix of
generated scenarios (several geometries, demands and penetrations) and the IntersectionZoo-format
fixtures of the tests, with every AV in a slot driven by the IDM expert. Every episode starts SUMO again:
``--restart load`` (default, what training does: ``libsumo.load`` with the new files) or ``close``
(``libsumo.close`` + ``libsumo.start``, what the fault recovery does).

Printed and written: resident memory (``VmRSS`` of ``/proc/self/status``) at the start, after the
warm-up episodes (``--warmup-episodes``) and at the end, the growth per episode after the warm-up (least
squares slope of RSS over episodes), and per episode SUMO's teleports and collisions
(:class:`~mrmel_sb3.ecodriving.metrics.EpisodeMetrics`).

    python benchmarks/soak.py                       # 3-5 minutes: 1200 episodes of 60-100 s
    python benchmarks/soak.py --episodes 50 --restart close --out /tmp/soak

Output (``--out``, default ``benchmarks/results/soak``): ``soak.csv`` (one row per episode),
``soak.md`` (summary) and ``soak.png`` (RSS over episodes).
"""

from __future__ import annotations

import argparse
import csv
import gc
import platform
import sys
import time
from pathlib import Path

import numpy as np

from mrmel_sb3.ecodriving.context import ApproachContext, make_context
from mrmel_sb3.ecodriving.experts import IDMExpert
from mrmel_sb3.ecodriving.scenarios import ScenarioSet
from mrmel_sb3.ecodriving.simulation import SlotSimulation

ROOT = Path(__file__).resolve().parents[1]
FIXTURES = ROOT / "tests" / "fixtures" / "intersectionzoo" / "testville"


def rss_mb() -> float:
    """Resident memory of this process (MB), from ``/proc/self/status`` (``resource`` elsewhere: peak)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def soak_scenarios(fixtures: bool = True) -> list:
    """Generated scenarios (3 geometries × 2 demands × 2 penetrations) plus the fixture intersections."""
    out = []
    geometries = {
        "small": ((2, 150.0), (1, 100.0), (2, 150.0), (1, 100.0)),
        "wide": ((3, 250.0), (2, 200.0), (3, 250.0), (2, 200.0)),
        "tee": ((2, 200.0), (2, 150.0), (1, 150.0)),
    }
    for name, legs in geometries.items():
        for demand in (300.0, 600.0):
            approaches = tuple(
                ApproachContext(
                    "ABCD"[i], lanes=lanes, length=length, speed_limit=13.4, grade=0.01 * (i - 1), demand=demand
                )
                for i, (lanes, length) in enumerate(legs)
            )
            for penetration in (0.3, 1.0):
                ctx = make_context(
                    f"soak-{name}-{demand:g}", approaches, cycle=60.0, n_green_phases=2, penetration=penetration
                )
                out.append(ctx)
    if fixtures and FIXTURES.is_dir():
        out += list(ScenarioSet.from_intersectionzoo(FIXTURES, penetration=0.5))
    return out


def slope(x: np.ndarray, y: np.ndarray) -> float:
    """Least-squares slope of ``y`` over ``x`` (0 with fewer than 2 points)."""
    if len(x) < 2:
        return 0.0
    return float(np.polyfit(x, y, 1)[0])


def run(args: argparse.Namespace) -> dict:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    gc.collect()
    rss_start = rss_mb()
    scenarios = soak_scenarios(fixtures=not args.no_fixtures)
    rng = np.random.default_rng(args.seed)
    sim = SlotSimulation(
        scenarios,
        n_slots=args.slots,
        horizon=args.horizon_max,
        warmup=args.warmup,
        seed=args.seed,
        cache_dir=args.cache_dir,
        auto_restart=False,
    )
    idm = IDMExpert(sim.layout)
    rows: list[dict] = []
    t0 = time.perf_counter()
    for episode in range(args.episodes):
        # episodes of varying length (10 s grid: the builder caches routes by horizon)
        sim.horizon = float(rng.choice(np.arange(args.horizon_min, args.horizon_max + 1e-9, 10.0)))
        if args.restart == "close":
            sim.close()
        t = time.perf_counter()
        obs = sim.reset()
        steps = 0
        while not sim.finished:
            obs = sim.step(idm.act(obs))[0]
            steps += 1
        m = sim.metrics()
        if args.gc:
            gc.collect()
        rows.append(
            {
                "episode": episode,
                "scenario": m.scenario,
                "penetration": float(sim.context.penetration),
                "seed": m.seed,
                "horizon_s": round(sim.horizon, 1),
                "steps": steps,
                "wall_s": round(time.perf_counter() - t, 3),
                "rss_mb": round(rss_mb(), 2),
                "departed": m.n_departed,
                "throughput": m.throughput,
                "teleports": m.teleports,
                "collisions": m.collisions,
            }
        )
        if episode == 0 or (episode + 1) % max(1, args.episodes // 10) == 0:
            print(
                f"episode {episode + 1:4d}/{args.episodes}: RSS {rows[-1]['rss_mb']:.1f} MB, "
                f"{rows[-1]['scenario']}, teleports {m.teleports}, collisions {m.collisions}",
                flush=True,
            )
    sim.close()
    gc.collect()
    total = time.perf_counter() - t0
    rss_end = rss_mb()
    ep = np.array([r["episode"] for r in rows], dtype=float)
    rss = np.array([r["rss_mb"] for r in rows])
    w = min(args.warmup_episodes, len(rows) - 1)
    after = ep >= w
    growth_kb = slope(ep[after], rss[after]) * 1024.0
    tele = np.array([r["teleports"] for r in rows])
    coll = np.array([r["collisions"] for r in rows])
    summary = {
        "episodes": len(rows),
        "restart": args.restart,
        "wall_s": total,
        "rss_start_mb": rss_start,
        "rss_after_warmup_mb": float(rss[w]),
        "rss_end_mb": rss_end,
        "rss_last_episode_mb": float(rss[-1]),
        "growth_kb_per_episode": growth_kb,
        "teleports_per_episode": float(tele.mean()),
        "collisions_per_episode": float(coll.mean()),
        "episodes_with_teleports": int((tele > 0).sum()),
        "episodes_with_collisions": int((coll > 0).sum()),
        "warmup_episodes": w,
    }
    with (out / "soak.csv").open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    _plot(out / "soak.png", ep, rss, w, summary)
    _report(out / "soak.md", args, summary, rows)
    print(
        f"RSS start {rss_start:.1f} MB, after {w} warm-up episodes {rss[w]:.1f} MB, end {rss_end:.1f} MB; "
        f"growth {growth_kb:+.1f} KB/episode after the warm-up; teleports/episode {tele.mean():.3f}, "
        f"collisions/episode {coll.mean():.3f}; {len(rows)} episodes in {total:.0f} s"
    )
    return summary


def _plot(path: Path, ep: np.ndarray, rss: np.ndarray, w: int, summary: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 3.5))
    ax.plot(ep + 1, rss, lw=1.2, label="RSS after the episode")
    ax.axvline(w + 1, color="grey", ls="--", lw=0.8, label=f"end of warm-up ({w} episodes)")
    ax.axhline(summary["rss_start_mb"], color="tab:green", ls=":", lw=0.8, label="RSS at start")
    ax.set_xlabel("sim episode")
    ax.set_ylabel("resident memory (MB)")
    ax.set_title(
        f"soak: {summary['episodes']} SUMO restarts ({summary['restart']}), "
        f"{summary['growth_kb_per_episode']:+.1f} KB/episode"
    )
    ax.legend(fontsize=8, loc="lower right")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _report(path: Path, args: argparse.Namespace, s: dict, rows: list[dict]) -> None:
    import libsumo

    by_scenario: dict[str, list[dict]] = {}
    for r in rows:
        by_scenario.setdefault(r["scenario"], []).append(r)
    lines = [
        "# Soak: SUMO restarts in one process",
        "",
        f"`python benchmarks/soak.py {' '.join(sys.argv[1:])}`".replace(
            "`python benchmarks/soak.py `", "`python benchmarks/soak.py`"
        ),
        "",
        f"{s['episodes']} sim episodes of {args.horizon_min:g}-{args.horizon_max:g} s (warm-up {args.warmup:g} s), "
        f"{args.slots} slots driven by the IDM expert, SUMO restarted every episode with `{s['restart']}`; "
        f"{len(by_scenario)} scenarios; {s['wall_s']:.0f} s wall. SUMO {getattr(libsumo, '__version__', '?')}, Python "
        f"{platform.python_version()}, {platform.machine()}.",
        "",
        "| | value |",
        "|---|---|",
        f"| RSS at start | {s['rss_start_mb']:.1f} MB |",
        f"| RSS after {s['warmup_episodes']} warm-up episodes | {s['rss_after_warmup_mb']:.1f} MB |",
        f"| RSS at the end (SUMO closed) | {s['rss_end_mb']:.1f} MB |",
        f"| growth after the warm-up (slope) | {s['growth_kb_per_episode']:+.1f} KB/episode |",
        f"| teleports per episode | {s['teleports_per_episode']:.3f} ({s['episodes_with_teleports']} episodes with "
        "any) |",
        f"| collisions per episode | {s['collisions_per_episode']:.3f} ({s['episodes_with_collisions']} episodes "
        "with any) |",
        "",
        "Per scenario:",
        "",
        "| scenario | episodes | mean wall (s) | teleports | collisions |",
        "|---|---:|---:|---:|---:|",
    ]
    for name, rs in sorted(by_scenario.items()):
        lines.append(
            f"| {name} | {len(rs)} | {np.mean([r['wall_s'] for r in rs]):.2f} | "
            f"{sum(r['teleports'] for r in rs)} | {sum(r['collisions'] for r in rs)} |"
        )
    lines += ["", "![RSS over episodes](soak.png)", ""]
    path.write_text("\n".join(lines))


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--episodes", type=int, default=1200, help="sim episodes (default 1200: 3-5 minutes)")
    p.add_argument("--horizon-min", type=float, default=60.0, help="shortest episode (s, warm-up included)")
    p.add_argument("--horizon-max", type=float, default=100.0, help="longest episode (s)")
    p.add_argument("--warmup", type=float, default=25.0, help="uncontrolled warm-up of each episode (s)")
    p.add_argument("--slots", type=int, default=32, help="AV slots")
    p.add_argument("--warmup-episodes", type=int, default=20, help="episodes before the growth is measured")
    p.add_argument(
        "--restart",
        choices=("load", "close"),
        default="load",
        help="how SUMO restarts: libsumo.load (training) or close + start (fault recovery)",
    )
    p.add_argument("--gc", action="store_true", help="gc.collect() after every episode")
    p.add_argument("--no-fixtures", action="store_true", help="only generated scenarios")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--cache-dir", default=None, help="builder cache (default: the builder's)")
    p.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "soak"))
    args = p.parse_args(argv)
    if args.episodes < 2 or not 0 < args.horizon_min <= args.horizon_max or args.horizon_min <= args.warmup:
        p.error("need --episodes >= 2 and warmup < horizon-min <= horizon-max")
    return run(args)


if __name__ == "__main__":
    main()
