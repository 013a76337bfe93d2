"""The ``mrmel-sb3`` command line end to end on a tiny budget: train (and resume), evaluate, compare, plot.

The one-line errors on bad input are rows of ``tests/experiments/test_bad_input_table.py``; only the one that needs a
trained run (an existing run folder without ``--resume``) is here.

One tiny MRMEL run is trained once for the module (:func:`run`) and reused, on the built-in Salt Lake City
dataset (the configs' default). Budget: 256 AV decisions in one simulation of 4 slots, rollouts of
``N_STEPS × SLOTS = 128`` slot-steps, 100 s episodes, 2 held-out tasks.
"""

from __future__ import annotations

import atexit
import csv
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from mrmel_sb3.experiments.cli import main

SUBPROCESS_TIMEOUT = 1200  # a limit for a hung command on a loaded 2-core machine, not a speed check

pytest.importorskip("libsumo")

ROOT = Path(__file__).resolve().parents[2]
CONFIG = ROOT / "configs" / "mrmel.yaml"

# Scenario builds go to a temporary cache for the test run, never ~/.cache. Set at import (collection), so
# that the forkserver the simulations' worker processes fork from, started later, inherits it.
if "MRMEL_SB3_CACHE" not in os.environ:
    _CACHE = tempfile.mkdtemp(prefix="mrmel-sb3-test-cache-")
    atexit.register(shutil.rmtree, _CACHE, ignore_errors=True)
    os.environ["MRMEL_SB3_CACHE"] = _CACHE

N_STEPS, SLOTS, N_SIMS = 32, 4, 1
ROLLOUT = N_STEPS * SLOTS * N_SIMS  # timesteps per PPO rollout
BUDGET = 2 * ROLLOUT  # AV decisions; an AV is not in every slot at every step, so training takes more rollouts
TINY = [
    "env.horizon=100",
    "env.n_train_scenarios=2",
    "env.n_test_scenarios=2",
    "env.penetration=[1.0]",
    f"env.n_sims={N_SIMS}",
    f"env.slots_per_sim={SLOTS}",
    f"ppo.n_steps={N_STEPS}",
    "ppo.batch_size=64",
    "ppo.n_epochs=2",
    "policy.net_arch=[16,16]",
    f"train.av_decisions={BUDGET}",
    f"train.checkpoint_freq={BUDGET // 2}",
    f"train.eval_freq={BUDGET}",
]
EXPERTS = ("glosa", "idm", "const_acc", "const_dec", "zero")
ROW_COLUMNS = [
    "method",
    "city",
    "penetration",
    "scenario",
    "scenario_index",
    "seed",
    "model_seed",
    "co2_per_vehicle",
    "throughput",
    "travel_time",
    "stops_per_vehicle",
    "vehicles",
    "teleports",
    "collisions",
    "colliding_vehicles",
    "sentinel_readings",
    "uncontrolled_av_share",
    "latitude",
    "longitude",
    "speed_limit",
    "cycle",
    "demand",
    "expert_shares",
    "horizon",
    "warmup",
    "step_length",
    "n_slots",
    "scenario_source",
    "emission_model",
    "settings_hash",
]
EVAL = ["--n-scenarios", "2", "--seeds", "0", "1", "--penetration", "0.5", "--penetration", "1.0", "--horizon", "100"]


def sets(overrides: list[str]) -> list[str]:
    return [arg for item in overrides for arg in ("--set", item)]


def cli(*args: str) -> int:
    return main([str(a) for a in args])


def one_line_error(capsys: pytest.CaptureFixture[str], *args: str) -> str:
    """Run the CLI expecting exit status 2 and a single ``mrmel-sb3: error: ...`` line on stderr."""
    capsys.readouterr()
    assert cli(*args) == 2
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("mrmel-sb3: error: "), err
    assert "Traceback" not in err
    return lines[0]


def read_csv(path: Path) -> tuple[list[str], list[dict[str, str]]]:
    with path.open(newline="") as fh:
        reader = csv.DictReader(fh)
        return list(reader.fieldnames or []), list(reader)


def scalars(log_dir: Path) -> dict[str, list[tuple[int, float]]]:
    from mrmel_sb3.experiments.plots import read_scalars

    return {tag: list(zip(s.tolist(), v.tolist())) for tag, (s, v) in read_scalars(log_dir).items()}


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny trained MRMEL run folder (trained once for the module)."""
    out = tmp_path_factory.mktemp("cli") / "run"
    assert cli("train", CONFIG, "--out", out, *sets(TINY), "--no-progress") == 0
    return out


@pytest.fixture(scope="module")
def evaluations(run: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Evaluation CSVs of the baseline (idm), glosa and the trained run, on the run's held-out scenarios."""
    folder = tmp_path_factory.mktemp("eval")
    out = {}
    for what in ("idm", "glosa", "sumo", str(run)):
        name = Path(what).name
        path = folder / f"{name}.csv"
        assert cli("evaluate", what, "--config", run / "config.yaml", *EVAL, "--workers", "2", "--out", path) == 0
        out[name] = path
    return out


# train ---------------------------------------------------------------------------------------------
def assert_share_steps(steps: list[int], num_timesteps: int) -> None:
    """Expert shares are logged at the end of every rollout that had an AV decision (not in one spent in the
    warm-up, before any AV is in a slot), at SB3's step count, the last at the end of training."""
    boundaries = list(range(ROLLOUT, num_timesteps + 1, ROLLOUT))
    assert steps and set(steps) <= set(boundaries) and steps == sorted(set(steps))
    assert steps[-1] == num_timesteps  # the rollout that spent the budget had decisions


def test_train_writes_model_checkpoints_and_tensorboard(run: Path) -> None:
    import json

    from stable_baselines3 import PPO

    assert (run / "model.zip").is_file() and (run / "config.yaml").is_file()
    model = PPO.load(run / "model.zip", device="cpu")
    # the budget counts AV decisions; training stops at the first rollout boundary after it is spent
    assert BUDGET <= model.av_decisions < BUDGET + ROLLOUT and model.num_timesteps % ROLLOUT == 0
    assert model.av_decisions <= model.num_timesteps  # at most one decision per slot-step
    assert json.loads((run / "done.json").read_text())["av_decisions"] == model.av_decisions
    latest = (run / "checkpoints" / "latest").read_text().strip()
    assert latest == f"step_{model.num_timesteps:012d}"  # the final checkpoint is named by SB3's step count
    assert (run / "checkpoints" / latest / "model.zip").is_file()
    assert (run / "checkpoints" / latest / "vecnormalize.pkl").is_file()
    meta = json.loads((run / "checkpoints" / latest / "meta.json").read_text())
    assert meta == {"num_timesteps": model.num_timesteps, "av_decisions": model.av_decisions}
    assert len(list((run / "checkpoints").glob("step_*"))) >= 2  # every BUDGET/2 AV decisions and at the end
    tags = scalars(run / "tb")
    for name in EXPERTS:
        assert f"mrmel/expert_share/{name}" in tags
    assert [step for step, _ in tags["env/faults"]] == list(range(ROLLOUT, model.num_timesteps + 1, ROLLOUT))
    assert {value for _, value in tags["env/faults"]} == {0.0}  # no SUMO fault in a healthy run
    assert_share_steps([step for step, _ in tags["mrmel/expert_share/glosa"]], model.num_timesteps)
    # eval_freq = BUDGET: one held-out evaluation, at the start of the rollout after the budget was spent (the
    # policy of the last update), logged although training stops in that rollout's first step
    curve = read_csv(run / "eval_curve.csv")[1]
    assert [(int(r["av_decisions"]), int(r["timesteps"]), float(r["penetration"])) for r in curve] == [
        (model.av_decisions, model.num_timesteps, 1.0)
    ]
    for name in ("emission_benefit_pct", "throughput_benefit_pct"):
        assert [step for step, _ in tags[f"eval/{name}"]] == [model.num_timesteps]
        # one penetration: the overall benefit is that penetration's
        assert tags[f"eval/{name}"] == tags[f"eval/p1/{name}"]
        assert tags[f"eval/{name}"][0][1] == pytest.approx(float(curve[0][name]), abs=1e-3)
    # expert shares and traffic metrics at evaluation (not only during training)
    shares = [tags[f"eval/p1/expert_share/{name}"][0][1] for name in EXPERTS]
    assert sum(shares) == pytest.approx(1.0, abs=1e-3)
    assert tags["eval/p1/co2_per_vehicle"][0][1] > 0 and tags["eval/p1/throughput"][0][1] > 0


def test_resume_extends_the_run_and_continues_its_log(
    run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import json

    from stable_baselines3 import PPO

    copy = tmp_path / "run"
    shutil.copytree(run, copy)
    first = PPO.load(run / "model.zip", device="cpu")
    total = 2 * BUDGET
    assert (
        cli("train", CONFIG, "--out", copy, *sets([*TINY, f"train.av_decisions={total}"]), "--resume", "--no-progress")
        == 0
    )
    assert (
        f"resuming mrmel from step_{first.num_timesteps:012d} at {first.av_decisions} AV decisions"
        in capsys.readouterr().out
    )
    model = PPO.load(copy / "model.zip", device="cpu")
    expected = model.num_timesteps  # whole rollouts: the budget rounds up to the rollout that spends it
    assert expected % ROLLOUT == 0 and total <= model.av_decisions < total + ROLLOUT
    assert expected > first.num_timesteps and model.av_decisions > first.av_decisions  # the count continued
    done = json.loads((copy / "done.json").read_text())
    assert (done["num_timesteps"], done["av_decisions"]) == (expected, model.av_decisions)
    assert (copy / "checkpoints" / "latest").read_text().strip() == f"step_{expected:012d}"
    # The same TensorBoard run folder, its steps continuing after the first run's (not restarting at 0).
    assert sorted(p.name for p in (copy / "tb").iterdir()) == ["mrmel_1"]
    assert len(list((copy / "tb" / "mrmel_1").glob("events.out.tfevents.*"))) == 2
    tags = scalars(copy / "tb")
    assert [step for step, _ in tags["env/faults"]] == list(range(ROLLOUT, expected + 1, ROLLOUT))
    steps = [step for step, _ in tags["mrmel/expert_share/glosa"]]
    assert_share_steps(steps, expected)
    assert any(step > first.num_timesteps for step in steps)
    # the resumed run evaluated again once its AV decisions passed the next multiple of eval_freq
    assert [step for step, _ in tags["eval/emission_benefit_pct"]] == [first.num_timesteps, expected]


def test_existing_run_without_resume_is_an_error(capsys: pytest.CaptureFixture[str], run: Path) -> None:
    before = (run / "config.yaml").read_text()
    line = one_line_error(capsys, "train", CONFIG, "--out", run, *sets(TINY))
    assert "already holds a run" in line and "--resume" in line
    assert (run / "config.yaml").read_text() == before


# evaluate ------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("name", "method", "penetrations"),
    [("idm", "idm", {0.0}), ("glosa", "glosa", {0.5, 1.0}), ("sumo", "sumo", {0.5, 1.0}), ("run", "mrmel", {0.5, 1.0})],
)
def test_evaluate_writes_one_row_per_episode(
    evaluations: dict[str, Path], name: str, method: str, penetrations: set[float]
) -> None:
    columns, rows = read_csv(evaluations[name])
    assert columns == ROW_COLUMNS
    # scenarios × penetrations × seeds; the baseline (everyone human) once per scenario × seed
    assert len(rows) == 2 * len(penetrations) * 2
    assert {r["method"] for r in rows} == {method}
    assert {float(r["penetration"]) for r in rows} == penetrations
    assert {int(r["seed"]) for r in rows} == {0, 1}
    assert {int(r["scenario_index"]) for r in rows} == {0, 1}
    assert len({(r["scenario"], r["seed"], r["penetration"]) for r in rows}) == len(rows)


def test_evaluations_share_the_held_out_scenarios(evaluations: dict[str, Path]) -> None:
    scenarios = [{r["scenario"] for r in read_csv(path)[1]} for path in evaluations.values()]
    assert scenarios[0] == scenarios[1] == scenarios[2] == scenarios[3]


def test_evaluate_one_expert_of_the_pools(
    run: Path, evaluations: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``evaluate expert:<name>`` drives every AV with one built-in expert, as the pools build it: GLOSA and
    SUMO's own driver give the rows of the fixed controllers; a bad name and a residual scale are refused."""
    outcome = ("scenario", "penetration", "seed", "co2_per_vehicle", "throughput", "stops_per_vehicle")
    for name in ("glosa", "sumo"):
        path = tmp_path / f"{name}.csv"
        assert (
            cli("evaluate", f"expert:{name}", "--config", run / "config.yaml", *EVAL, "--workers", "2", "--out", path)
            == 0
        )
        rows = read_csv(path)[1]
        assert {r["method"] for r in rows} == {f"{name}_expert"}
        assert [tuple(r[k] for k in outcome) for r in rows] == [
            tuple(r[k] for k in outcome) for r in read_csv(evaluations[name])[1]
        ]
    assert "expert 'pid' is unknown; allowed: expert:<one of ['glosa'" in one_line_error(
        capsys, "evaluate", "expert:pid", "--out", tmp_path / "x.csv"
    )
    assert "--residual-scale=0.0 is invalid for 'expert:idm_av'" in one_line_error(
        capsys, "evaluate", "expert:idm_av", "--residual-scale", "0", "--out", tmp_path / "x.csv"
    )


# compare and plot ----------------------------------------------------------------------------------
def test_compare_writes_the_table(evaluations: dict[str, Path], tmp_path: Path) -> None:
    out = tmp_path / "table"
    assert cli("compare", *evaluations.values(), "--out", out) == 0
    _, rows = read_csv(out / "table.csv")
    assert sorted((r["method"], float(r["penetration"])) for r in rows) == [
        ("glosa", 0.5),
        ("glosa", 1.0),
        ("mrmel", 0.5),
        ("mrmel", 1.0),
        ("sumo", 0.5),
        ("sumo", 1.0),
    ]
    assert all(int(r["n_scenarios"]) == 2 and int(r["n_seeds"]) == 2 for r in rows)
    md = (out / "table.md").read_text().strip().splitlines()
    assert len(md) == 2 + 3  # header, separator, one row per method (the paper's order, the reference first)
    assert md[2].startswith("| sumo |") and md[3].startswith("| glosa |") and md[4].startswith("| mrmel |")


def assert_png(path: Path, height: int, width: int) -> None:
    """A PNG of the figure's size (figsize × 120 dpi) that is not blank: a good share of non-white pixels."""
    from matplotlib import image

    pixels = image.imread(path)
    assert pixels.shape[:2] == (height, width)
    ink = (pixels[..., :3] < 0.9).any(axis=-1)
    assert 0.02 < ink.mean() < 0.9, ink.mean()  # axes, labels and data drawn, not a blank or black canvas
    assert pixels[..., :3].std() > 0.05


def test_plot_usage(run: Path, tmp_path: Path, figures: list) -> None:
    out = tmp_path / "usage.png"
    assert cli("plot", "usage", run / "tb", "--out", out) == 0
    assert_png(out, int(4.8 * 120), 8 * 120)
    (fig,) = figures
    ax = fig.axes[0]
    fig.canvas.draw()  # the legend sits below the axes, clear of the return axis's label on the right
    assert ax.get_legend().get_window_extent().y1 <= ax.get_window_extent().y0
    shares = {line.get_label(): line for line in ax.get_lines()}
    assert sorted(shares) == sorted(EXPERTS)  # one curve per expert, named after it
    logged = scalars(run / "tb")
    # the mean return (right axis) is in the legend whenever SB3 logged one (a finished AV episode)
    has_return = "rollout/ep_rew_mean" in logged
    assert ("mean episode return (right)" in [t.get_text() for t in ax.get_legend().get_texts()]) == has_return
    decisions = dict(logged["time/av_decisions"])  # the x axis: AV decisions at each rollout's end
    for name, line in shares.items():  # in percent, against the AV decisions of the logged steps
        steps, values = zip(*logged[f"mrmel/expert_share/{name}"])
        np.testing.assert_array_equal(line.get_xdata(), [decisions[s] for s in steps])
        np.testing.assert_allclose(line.get_ydata(), 100 * np.asarray(values))
    total = sum(np.asarray(line.get_ydata()) for line in shares.values())
    np.testing.assert_allclose(total, 100.0, rtol=1e-4)  # hard gating: the shares of every rollout sum to 100 %
    assert ax.get_xlabel() == "AV decisions" and "%" in ax.get_ylabel()


def test_plot_benefits(evaluations: dict[str, Path], tmp_path: Path, figures: list) -> None:
    from matplotlib.collections import LineCollection

    from mrmel_sb3.experiments.compare import read_rows
    from mrmel_sb3.experiments.plots import per_scenario_benefits

    out = tmp_path / "benefits.png"
    # the 100 % rows, as the expected values below (without --penetration the plot pools every penetration)
    assert cli("plot", "benefits", evaluations["run"], evaluations["idm"], "--method", "mrmel", "--penetration", "1",
               "--out", out) == 0  # fmt: skip
    assert_png(out, int(6.4 * 120), int(12.5 * 120))
    (fig,) = figures
    ax = fig.axes[0]
    rows = read_rows([evaluations["run"], evaluations["idm"]])
    expected = per_scenario_benefits(
        [r for r in rows if r["method"] == "idm" or float(r["penetration"]) == 1.0], "mrmel"
    )
    # The real intersections have latitude/longitude: a map, one point per held-out task coloured by its benefit,
    # over the city's roads (tests/experiments/test_benefit_map.py checks the map itself).
    assert len(expected) == 2 and ax.get_xlabel() == "longitude (°)" and ax.get_ylabel() == "latitude (°)"
    (points,) = [c for c in ax.collections if not isinstance(c, LineCollection)]
    # each marker sits on its task's approach: within its intersection's net, a few hundred metres of its position
    lonlat = np.asarray([[float(r["longitude"]), float(r["latitude"])] for r in expected])
    np.testing.assert_allclose(points.get_offsets(), lonlat, atol=0.015)
    np.testing.assert_allclose(points.get_array(), [r["emission_benefit_pct"] for r in expected])


def test_evaluation_rows_carry_expert_shares_and_the_usage_table(
    evaluations: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from mrmel_sb3.experiments.evaluation import parse_shares

    _, model_rows = read_csv(evaluations["run"])
    decided = 0
    for r in model_rows:
        shares = parse_shares(r["expert_shares"])
        # an episode in which no AV reached the control region in the short horizon has no decision: all 0
        assert list(shares) == list(EXPERTS) and min(abs(sum(shares.values()) - 1.0), sum(shares.values())) < 1e-3
        decided += sum(shares.values()) > 0.5
        assert float(r["speed_limit"]) > 0 and float(r["cycle"]) > 0 and float(r["demand"]) > 0
    assert decided >= len(model_rows) // 2
    assert all(r["expert_shares"] == "" for r in read_csv(evaluations["glosa"])[1])  # fixed controllers: none
    out = tmp_path / "usage"
    assert cli("plot", "expert-shares", evaluations["run"], evaluations["glosa"], "--out", out) == 0
    _, table = read_csv(out / "expert_usage.csv")
    overall = [r for r in table if r["feature"] == "all"]
    for pen in {r["penetration"] for r in overall}:  # "all tasks" = the vehicle-weighted mean of the rows
        rows = [r for r in model_rows if r["penetration"] == pen]
        weights = np.array([float(r["vehicles"]) for r in rows])
        for e in EXPERTS:
            expected = np.average([parse_shares(r["expert_shares"])[e] for r in rows], weights=weights)
            (cell,) = [r for r in overall if r["penetration"] == pen and r["expert"] == e]
            assert float(cell["share"]) == pytest.approx(expected, abs=1e-4)
    assert {r["feature"] for r in table} == {"all", "demand", "speed_limit", "cycle"}
    assert_png(out / "expert_usage.png", int(3.8 * 120), int((3.2 * 4 + 1.5) * 120))
    assert "glosa" in (out / "expert_usage.md").read_text()
    assert "no row has expert_shares" in one_line_error(capsys, "plot", "expert-shares", evaluations["glosa"])


@pytest.mark.parametrize("what", ["run", "idm", "expert:idm_av"])
def test_plot_time_space(run: Path, tmp_path: Path, what: str, figures: list) -> None:
    out = tmp_path / "time_space.png"
    target = run if what == "run" else what
    assert cli("plot", "time-space", target, "--config", run / "config.yaml", "--horizon", "60", "--out", out) == 0
    assert_png(out, 5 * 120, 8 * 120)
    (fig,) = figures
    lines = fig.axes[0].get_lines()
    dashed = [line for line in lines if line.get_linestyle() == "--"]  # AVs
    solid_black = [line for line in lines if line.get_linestyle() == "-" and line.get_color() == "black"]  # humans
    signal = [line for line in lines if line.get_linewidth() == 4]  # the signal state at the stop line
    assert signal and len(dashed) + len(solid_black) + len(signal) == len(lines)
    legend = [t.get_text() for t in fig.axes[0].get_legend().get_texts()]
    assert legend[:2] == ["human driver", "AV (one colour each)"] and "red" in legend
    if what == "idm":
        assert not dashed and solid_black  # the baseline: everyone human
    else:
        assert dashed  # the trained policy (or the expert) drives AVs (the run's penetration is 1.0)
    if what.startswith("expert:"):
        assert "expert idm_av" in fig.axes[0].get_title()


# the console entry ---------------------------------------------------------------------------------
def test_module_entry_point_exit_status(evaluations: dict[str, Path], tmp_path: Path) -> None:
    ok = subprocess.run(
        [
            sys.executable,
            "-m",
            "mrmel_sb3.experiments.cli",
            "compare",
            *map(str, evaluations.values()),
            "--out",
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
        timeout=SUBPROCESS_TIMEOUT,
    )
    assert ok.returncode == 0, ok.stderr
    assert (tmp_path / "table.md").is_file() and "wrote" in ok.stdout
    # ``python -m mrmel_sb3`` is the same command line
    bad = subprocess.run(
        [sys.executable, "-m", "mrmel_sb3", "train", str(CONFIG), "--set", "ppo.bogus=1"],
        capture_output=True,
        text=True,
        timeout=SUBPROCESS_TIMEOUT,
        cwd=tmp_path,
    )
    assert bad.returncode == 2
    assert bad.stderr.strip().splitlines() == [bad.stderr.strip()]
    assert bad.stderr.startswith("mrmel-sb3: error: ppo.bogus is an unknown key")


@pytest.mark.skipif(shutil.which("mrmel-sb3") is None, reason="console script not installed")
def test_console_script_exit_status(tmp_path: Path) -> None:
    done = subprocess.run(
        ["mrmel-sb3", "evaluate", "idm", "--n-scenarios", "-1", "--out", str(tmp_path / "x.csv")],
        capture_output=True,
        text=True,
        timeout=SUBPROCESS_TIMEOUT,
    )
    assert done.returncode == 2
    assert done.stderr.startswith("mrmel-sb3: error: --n-scenarios=-1 is invalid")


def _interrupted_train(out: Path, budget_sets: list[str], ready: Any) -> str:
    """``mrmel-sb3 train`` in its own process group, Ctrl-C (SIGINT to the group) once ``ready()``: its stderr."""
    import shlex
    import signal
    import time

    overrides = [*[x for x in TINY if not x.startswith("train.")], *budget_sets]
    cmd = [sys.executable, "-m", "mrmel_sb3", "train", "mrmel", "--out", str(out), "--no-progress", *sets(overrides)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        assert proc.stdout is not None
        for line in proc.stdout:  # the run line: training started
            if "AV decisions (0 done)" in line:
                break
        deadline = time.monotonic() + SUBPROCESS_TIMEOUT  # a limit for a hung run, not a speed check
        while not ready() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.5)
        os.killpg(proc.pid, signal.SIGINT)
        _, err = proc.communicate(timeout=SUBPROCESS_TIMEOUT)
    finally:
        if proc.poll() is None:  # pragma: no cover - a hung run
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 130, err
    hint = err.strip().splitlines()[-1]
    assert hint.startswith("mrmel-sb3: interrupted"), err
    assert str(out) in hint and shlex.quote("policy.net_arch=[16,16]") in hint  # the run folder, the same config
    return hint


def _run_hint(hint: str, *extra: str) -> subprocess.CompletedProcess:
    """Run the command a hint prints (between backticks), as ``python -m mrmel_sb3``."""
    import shlex

    command = shlex.split(hint.split("`")[1])
    assert command[0] == "mrmel-sb3"
    return subprocess.run([sys.executable, "-m", "mrmel_sb3", *command[1:], *extra, "--no-progress"],
                          capture_output=True, text=True, timeout=SUBPROCESS_TIMEOUT)  # fmt: skip


@pytest.mark.slow
def test_ctrl_c_prints_a_command_that_works(tmp_path: Path) -> None:
    """Ctrl-C during training names the command that continues: start over before the first checkpoint (nothing
    to resume), ``--resume`` after it; each printed command runs."""
    far = ["train.av_decisions=1000000", "train.eval_freq=0"]
    early = tmp_path / "early"
    hint = _interrupted_train(early, [*far, "train.checkpoint_freq=1000000"], ready=lambda: True)
    assert "before the first checkpoint" in hint and "nothing to resume" in hint and "--resume" not in hint
    # the same run, now with a budget that ends: the printed command starts it over in the same folder
    done = _run_hint(hint, *sets([f"train.av_decisions={ROLLOUT}"]))
    assert done.returncode == 0, done.stderr
    assert (early / "done.json").is_file()

    late = tmp_path / "late"
    hint = _interrupted_train(late, [*far, f"train.checkpoint_freq={ROLLOUT // 2}"],
                              ready=lambda: (late / "checkpoints" / "latest").is_file())  # fmt: skip
    assert "; resume from step_" in hint and hint.endswith("--resume`"), hint
    done = _run_hint(hint, *sets(["train.av_decisions=1"]))  # resume; the checkpoint already spent that budget
    assert done.returncode == 0, done.stderr
    assert "resuming mrmel from step_" in done.stdout and (late / "done.json").is_file()


def test_every_flag_has_help() -> None:
    """``--help`` documents every flag and argument of every subcommand."""
    import argparse

    from mrmel_sb3.experiments.cli import _parser

    missing = []

    def walk(parser: argparse.ArgumentParser, name: str) -> None:
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction):
                for sub_name, sub in action.choices.items():
                    walk(sub, f"{name} {sub_name}")
            elif not isinstance(action, argparse._HelpAction | argparse._VersionAction) and not action.help:
                missing.append(f"{name} {'/'.join(action.option_strings) or action.dest}")

    walk(_parser(), "mrmel-sb3")
    assert not missing, missing


def test_every_optional_value_states_its_default() -> None:
    """An optional flag that takes a value says in ``--help`` what applies without it."""
    import argparse

    from mrmel_sb3.experiments.cli import _parser

    silent = []

    def walk(parser: argparse.ArgumentParser, name: str) -> None:
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction):
                for sub_name, sub in action.choices.items():
                    walk(sub, f"{name} {sub_name}")
            elif (
                action.option_strings
                and action.nargs != 0  # flags (store_true, --help, --version) take no value
                and not action.required
                and action.default != []  # repeatable additions (--set, --reference): nothing by default
                and "default" not in (action.help or "")
            ):
                silent.append(f"{name} {action.option_strings[0]}")

    walk(_parser(), "mrmel-sb3")
    assert not silent, silent
    evaluate = _parser()._subparsers._group_actions[0].choices["evaluate"].format_help()  # type: ignore[union-attr]
    for flag in ("--seeds", "--penetration", "--n-scenarios", "--method"):
        assert flag in evaluate
    quickstart = _parser()._subparsers._group_actions[0].choices["quickstart"].format_help()  # type: ignore[union-attr]
    assert "AV decisions" in quickstart and "not env timesteps" in quickstart


def test_baseline_without_config_follows_the_packaged_configs(tmp_path: Path) -> None:
    """``evaluate idm`` without ``--config`` uses the packaged ``idm`` config: the same tasks, slots and
    settings as the packaged learned configs, so its rows compare with theirs."""
    from mrmel_sb3.experiments.config import load_config
    from mrmel_sb3.experiments.evaluation import settings_hash

    out = tmp_path / "idm.csv"
    args = ["evaluate", "idm", "--n-scenarios", "1", "--seeds", "0", "--horizon", "60", "--out", out]
    assert cli(*args) == 0
    (row,) = read_csv(out)[1]
    env = load_config(CONFIG.parent / "mrmel.yaml").env
    # the settings a row of a model trained with the packaged mrmel config would carry (same --horizon)
    model_row = {
        "horizon": 60.0,
        "warmup": env.warmup,
        "step_length": 0.5,
        "n_slots": env.slots_per_sim,
        "scenario_source": f"{env.dataset}:{env.tasks}:{env.eval_split}",
        "emission_model": env.emission_model,
    }
    assert row["settings_hash"] == settings_hash(model_row)


def test_evaluated_rows_carry_the_models_training_seed(run: Path, tmp_path: Path) -> None:
    """``evaluate RUN`` writes the run's ``train.seed`` as ``model_seed``: rows of independently trained
    models of one method pool into one cell of ``compare`` (its CI spans them)."""
    import yaml

    config = yaml.safe_load((run / "config.yaml").read_text())
    config["train"]["seed"] = 7
    (tmp_path / "seed7.yaml").write_text(yaml.safe_dump(config))
    out = tmp_path / "m.csv"
    args = [
        "evaluate",
        run,
        "--config",
        tmp_path / "seed7.yaml",
        "--n-scenarios",
        "1",
        "--seeds",
        "0",
        "--penetration",
        "1.0",
        "--horizon",
        "60",
        "--out",
        out,
    ]
    assert cli(*args) == 0
    assert {r["model_seed"] for r in read_csv(out)[1]} == {"7"}
