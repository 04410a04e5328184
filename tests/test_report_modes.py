"""`ecd report --mode robustness` and `--mode sne-vs-random`: the paired tables over hand-made episodes
tables, against numbers computed here with plain loops, and their one-line errors."""

from __future__ import annotations

import csv
import json
import math

import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from clikit import report_error_line
from typer.testing import CliRunner

from cli import app

runner = CliRunner()
Z = 1.959963984540054  # the 95 % normal quantile
NO_SHIFT = (0.0, 0.0, 0.0)


def _episode(sid: str, planner: str, ar: float, shift: tuple[float, float, float], protocol: str) -> dict:
    """One row of an `ecd eval` episodes table (the columns pipeline/episodes/episode_runner.py writes)."""
    mode = "none" if shift == NO_SHIFT else "both"
    row = {
        "scenario_id": sid, "protocol": protocol, "intention": "straight", "planner": planner,
        "planner_spec": planner, "dynamics": "bicycle", "agents": "reactive", "shift_mode": mode,
        "max_xy": 0.0 if mode == "none" else 5.0, "max_yaw_deg": 0.0 if mode == "none" else 20.0, "seed": 0,
        "setting": f"reactive__{mode}", "shift_dx": shift[0], "shift_dy": shift[1], "shift_dyaw": shift[2],
        "offroad": False, "collision": False,
    }  # fmt: skip
    if protocol == "full-episode":
        return row | {"ar_mean": ar, "ar90": ar >= 0.6, "log_progress": 0.9}
    return row | {"arrived": bool(ar), "progress": 0.9}


def _write_run(run_dir, rows: list[dict], capacity: int | None = None) -> str:
    """An `ecd eval` output directory: episodes.parquet and a config.json with the store's dataset record."""
    run_dir.mkdir(parents=True)
    pq.write_table(pa.Table.from_pylist(rows), run_dir / "episodes.parquet")
    record = {"capacity": capacity, "womd_version": None, "roadgraph_points": {"min": 100, "max": 900}}
    (run_dir / "config.json").write_text(json.dumps({"store_dataset": record}))
    return str(run_dir)


def _run(run_dir, planner: str, ar: dict[str, float], shifts=None, protocol="full-episode", **kw) -> str:
    """A run of one planner: scenario -> its primary metric, scenario -> shift (default none)."""
    shifts = shifts or {}
    rows = [_episode(sid, planner, v, shifts.get(sid, NO_SHIFT), protocol) for sid, v in ar.items()]
    return _write_run(run_dir, rows, **kw)


def _mean(values: list[float]) -> float:
    return sum(values) / len(values)


def _normal_interval(values: list[float]) -> tuple[float, float, float]:
    """(mean, low, high): mean ± z·s/√n with the sample standard deviation s."""
    m = _mean(values)
    s = math.sqrt(sum((v - m) ** 2 for v in values) / (len(values) - 1))
    half = Z * s / math.sqrt(len(values))
    return m, m - half, m + half


def _wilson(values: list[float]) -> tuple[float, float, float]:
    """(value, low, high) [%] of the Wilson interval at the mean of [0, 1] values."""
    n, p = len(values), _mean(values)
    centre = (p + Z * Z / (2 * n)) / (1 + Z * Z / n)
    half = Z * math.sqrt(p * (1 - p) / n + Z * Z / (4 * n * n)) / (1 + Z * Z / n)
    return 100 * p, 100 * max(0.0, centre - half), 100 * min(1.0, centre + half)


def _signed(d: tuple[float, float, float]) -> str:
    """A (mean, low, high) difference as the tables print it, ' n.s.' where the interval contains 0."""
    mark = "" if d[1] > 0 or d[2] < 0 else " n.s."
    return f"{d[0]:+.2f} [{d[1]:+.2f}, {d[2]:+.2f}]{mark}"


# ---------------------------------------------------------------------------------------- robustness

IDS = ["s1", "s2", "s3", "s4", "s5"]
SHIFTS = {"s1": (1.0, -2.0, 0.1), "s2": (0.5, 0.0, -0.2), "s3": (-3.0, 1.0, 0.3), "s4": (0.0, 4.0, 0.0),
          "s5": (2.0, 2.0, -0.1), "s6": (1.0, 1.0, 1.0)}  # fmt: skip
IL = ({"s1": 1.0, "s2": 0.8, "s3": 0.6, "s4": 1.0, "s5": 0.4}, {"s1": 0.2, "s2": 0.8, "s3": 0.0, "s4": 0.6, "s5": 0.4})
# s6: in PPO's runs only, so left out of every planner's loss
PPO = ({"s1": 0.8, "s2": 1.0, "s3": 0.6, "s4": 0.8, "s5": 0.6, "s6": 1.0},
       {"s1": 0.6, "s2": 0.8, "s3": 0.4, "s4": 0.8, "s5": 0.2, "s6": 0.0})  # fmt: skip


@pytest.fixture
def robustness_runs(tmp_path) -> list[str]:
    """IL's unshifted run (with a second planner: named as RUN#PLANNER), IL's and PPO's shifted runs, PPO's
    unshifted run: the arguments of `--mode robustness` in (unshifted, shifted) order."""
    il_rows = [_episode(sid, p, v, NO_SHIFT, "full-episode") for p in ("il-bicycle:il", "expert")
               for sid, v in IL[0].items()]  # fmt: skip
    il_unshifted = _write_run(tmp_path / "il-unshifted", il_rows)
    return [
        f"{il_unshifted}#il-bicycle:il",
        _run(tmp_path / "il-shifted", "il-bicycle:il", IL[1], SHIFTS),
        _run(tmp_path / "ppo-unshifted", "ppo-bicycle:ppo", PPO[0]),
        _run(tmp_path / "ppo-shifted", "ppo-bicycle:ppo", PPO[1], SHIFTS),
    ]


def test_robustness_gives_each_planners_loss_and_its_paired_difference_to_the_baselines(robustness_runs, tmp_path):
    out = tmp_path / "tables" / "robustness"
    res = runner.invoke(app, ["report", "--mode", "robustness", *robustness_runs, "--out", str(out)])
    assert res.exit_code == 0, res.output
    losses = {name: [100 * (runs[0][i] - runs[1][i]) for i in IDS] for name, runs in (("il", IL), ("ppo", PPO))}
    il_loss, ppo_loss = _normal_interval(losses["il"]), _normal_interval(losses["ppo"])
    diff = _normal_interval([p - b for p, b in zip(losses["ppo"], losses["il"], strict=True)])
    lines = res.output.splitlines()
    assert lines[0].startswith("Loss of AR[95:75] from the unshifted to the shifted setting, per scenario (5 scenarios")
    il_mean = (100 * _mean([IL[0][i] for i in IDS]), 100 * _mean([IL[1][i] for i in IDS]))
    assert (f"| il-bicycle:il | {il_mean[0]:.2f} | {il_mean[1]:.2f} | "
            f"{il_loss[0]:.2f} [{il_loss[1]:.2f}, {il_loss[2]:.2f}] | baseline |") in lines  # fmt: skip
    ppo_line = next(line for line in lines if line.startswith("| ppo-bicycle:ppo |"))
    assert ppo_line.endswith(f"| {_signed(diff)} |")
    assert f"| {ppo_loss[0]:.2f} [{ppo_loss[1]:.2f}, {ppo_loss[2]:.2f}] |" in ppo_line
    # OUT.md holds the printed table, OUT.csv its rows; nothing half-written is left beside them
    assert lines[-1] == f"wrote {out}.md and {out}.csv"
    assert (tmp_path / "tables" / "robustness.md").read_text() == "\n".join(lines[:-1]) + "\n"
    rows = list(csv.DictReader((tmp_path / "tables" / "robustness.csv").open()))
    assert [r["planner"] for r in rows] == ["il-bicycle:il", "ppo-bicycle:ppo"]
    assert float(rows[1]["dloss"]) == pytest.approx(diff[0]) and float(rows[1]["dloss_low"]) == pytest.approx(diff[1])
    assert float(rows[0]["loss_high"]) == pytest.approx(il_loss[2]) and rows[0]["dloss"] == ""
    assert sorted(p.name for p in (tmp_path / "tables").iterdir()) == ["robustness.csv", "robustness.md"]


def test_robustness_reads_the_primary_metric_of_end_at_arrival_runs(tmp_path):
    arrived = ({"a": 1, "b": 1, "c": 0}, {"a": 0, "b": 1, "c": 0})
    shifts = dict.fromkeys(arrived[1], (1.0, 0.0, 0.0))
    runs = [_run(tmp_path / "u", "idm", arrived[0], protocol="end-at-arrival"),
            _run(tmp_path / "s", "idm", arrived[1], shifts, protocol="end-at-arrival")]  # fmt: skip
    res = runner.invoke(app, ["report", "--mode", "robustness", *runs])
    assert res.exit_code == 0, res.output
    loss = _normal_interval([100.0, 0.0, 0.0])
    assert f"| idm | 66.67 | 33.33 | {loss[0]:.2f} [{loss[1]:.2f}, {loss[2]:.2f}] | baseline |" in res.output
    assert res.output.startswith("Loss of AR from")


def test_robustness_refuses_what_cannot_be_paired(robustness_runs, tmp_path):
    il_unshifted = robustness_runs[0].partition("#")[0]
    robust = ["--mode", "robustness"]
    assert "in (unshifted, shifted) pairs" in report_error_line([*robust, *robustness_runs[:3]])
    line = report_error_line([*robust, il_unshifted, *robustness_runs[1:]])
    assert "holds planners il-bicycle:il, expert; name one as RUN#PLANNER" in line
    assert "no episodes of planner 'nobody'" in report_error_line(
        [*robust, f"{il_unshifted}#nobody", *robustness_runs[1:]]
    )
    other = {sid: (v[0] + 0.5, *v[1:]) for sid, v in SHIFTS.items()}
    moved = _run(tmp_path / "ppo-moved", "ppo-bicycle:ppo", PPO[1], other)
    line = report_error_line([*robust, *robustness_runs[:3], moved])
    assert "the shifted runs faced different shifts (scenario 's1')" in line
    line = report_error_line([*robust, *robustness_runs[:2], robustness_runs[2], robustness_runs[1]])
    assert "a pair is one planner's unshifted and shifted runs" in line
    assert "--baseline applies to --mode compare" in report_error_line([*robust, *robustness_runs, "--baseline", "x"])
    arrival = _run(tmp_path / "arrival", "ppo-bicycle:ppo", PPO[1], SHIFTS, protocol="end-at-arrival")
    assert "different protocols" in report_error_line([*robust, *robustness_runs[:3], arrival])
    known = _run(tmp_path / "known", "ppo-bicycle:ppo", PPO[1], SHIFTS, capacity=20_000)
    assert "different roadgraph capacity" in report_error_line([*robust, *robustness_runs[:3], known])
    assert "no episodes.parquet" in report_error_line([*robust, *robustness_runs[:3], str(tmp_path / "nothing")])


# ------------------------------------------------------------------------------------- sne-vs-random

VAL = ["v1", "v2", "v3", "v4", "v5", "v6"]
SUBSETS = {  # (method, seed) -> AR[95:75] per validation scenario, K = 100, reactive agents
    ("sne", 0): [1.0, 0.8, 0.0, 1.0, 0.6, 0.4],
    ("random", 0): [0.8, 0.8, 0.2, 0.6, 0.6, 0.0],
    ("sne", 1): [1.0, 1.0, 0.4, 0.8, 0.6, 0.2],
    ("random", 1): [1.0, 0.6, 0.4, 0.8, 0.2, 0.2],
}


@pytest.fixture
def subset_dir(tmp_path):
    """A folder of runs as scripts/sne_synthetic.sh leaves it: two complete seeds of K = 100, an SNE run of
    K = 400 without its random twin, an IL run, a folder of another name and a run still being evaluated."""
    runs = tmp_path / "sne"
    for (method, seed), values in SUBSETS.items():
        scores = dict(zip(VAL, values, strict=True))
        _run(runs / f"eval-ppo-{method}-100-s{seed}-reactive", f"ppo-bicycle:ppo-{method}", scores)
    _run(runs / "eval-ppo-sne-400-s0-reactive", "ppo-bicycle:ppo-sne-400", dict.fromkeys(VAL, 1.0))
    _run(runs / "eval-il-sne-100-s0-reactive", "il-bicycle:il-sne", dict.fromkeys(VAL, 0.0))
    _run(runs / "report-reactive", "expert", dict.fromkeys(VAL, 1.0))
    (runs / "eval-ppo-random-400-s0-reactive").mkdir()  # no episodes.parquet yet: left out
    return runs


def test_sne_vs_random_pairs_each_seed_and_the_mean_over_seeds(subset_dir, tmp_path):
    out = tmp_path / "sne-vs-random-ppo"
    res = runner.invoke(app, ["report", "--mode", "sne-vs-random", str(subset_dir), "--trainer", "ppo",
                              "--out", str(out)])  # fmt: skip
    assert res.exit_code == 0, res.output
    lines = res.output.splitlines()
    assert lines[0].startswith("PPO on SNE-sampled against random subsets: AR[95:75] [%]")
    body = [line for line in lines[: lines.index("", 2)] if line.startswith("| 100 |")]  # the first table
    assert len(body) == 3 and not any(line.startswith("| 400 |") for line in lines)  # K = 400 has no random run
    for seed, line in enumerate(body[:2]):
        sne, rnd = SUBSETS[("sne", seed)], SUBSETS[("random", seed)]
        ws, wr = _wilson(sne), _wilson(rnd)
        d = _normal_interval([100 * (a - b) for a, b in zip(sne, rnd, strict=True)])
        assert line == (f"| 100 | reactive | {seed} | {ws[0]:.2f} [{ws[1]:.2f}, {ws[2]:.2f}] | "
                        f"{wr[0]:.2f} [{wr[1]:.2f}, {wr[2]:.2f}] | {_signed(d)} |")  # fmt: skip
    seed_mean = {m: [(SUBSETS[(m, 0)][i] + SUBSETS[(m, 1)][i]) / 2 for i in range(len(VAL))] for m in ("sne", "random")}
    d = _normal_interval([100 * (a - b) for a, b in zip(seed_mean["sne"], seed_mean["random"], strict=True)])
    assert body[2] == (f"| 100 | reactive | mean of 2 | {100 * _mean(seed_mean['sne']):.2f} | "
                       f"{100 * _mean(seed_mean['random']):.2f} | {_signed(d)} |")  # fmt: skip
    rows = list(csv.DictReader(out.with_suffix(".csv").open()))
    assert [(r["seed"], r["seeds"]) for r in rows] == [("0", "1"), ("1", "1"), ("", "2")]
    assert float(rows[2]["diff"]) == pytest.approx(d[0]) and float(rows[2]["diff_high"]) == pytest.approx(d[2])
    assert out.with_suffix(".md").read_text() == "\n".join(lines[:-1]) + "\n"


CLASSES = {  # validation scenario -> (intention, family); AR per (method, seed) below
    "synth-val-grid-0000-00-0": ("straight", "grid"), "synth-val-grid-0000-01-0": ("straight", "grid"),
    "synth-val-grid-0000-02-0": ("turning_left", "grid"), "synth-val-highway-0001-00-0": ("straight", "highway"),
    "synth-val-highway-0001-01-0": ("turning_left", "highway"),
    "synth-val-highway-0001-02-0": ("turning_left", "highway"),
    "synth-val-roundabout-0002-00-0": ("u_turn_left", "roundabout"),
}  # fmt: skip
CLASS_AR = {
    ("sne", 0): [1.0, 0.6, 0.8, 1.0, 0.4, 1.0, 0.2], ("random", 0): [1.0, 0.8, 0.2, 1.0, 0.0, 0.6, 0.6],
    ("sne", 1): [0.8, 1.0, 1.0, 0.6, 0.6, 0.8, 0.4], ("random", 1): [1.0, 0.8, 0.4, 0.4, 0.2, 0.8, 0.0],
}  # fmt: skip


def test_sne_vs_random_by_class_pairs_within_each_class_and_averages_over_classes(tmp_path):
    runs = tmp_path / "sne"
    ids = list(CLASSES)
    for (method, seed), values in CLASS_AR.items():
        rows = [_episode(sid, f"ppo-bicycle:{method}", v, NO_SHIFT, "full-episode") | {"intention": CLASSES[sid][0]}
                for sid, v in zip(ids, values, strict=True)]  # fmt: skip
        _write_run(runs / f"eval-ppo-{method}-100-s{seed}-reactive", rows)
    out = tmp_path / "rep"
    res = runner.invoke(app, ["report", "--mode", "sne-vs-random", str(runs), "--out", str(out)])
    assert res.exit_code == 0, res.output
    # by hand: the per-scenario mean over the two seeds, then the paired difference within each class
    mean = {
        m: [100 * (CLASS_AR[(m, 0)][i] + CLASS_AR[(m, 1)][i]) / 2 for i in range(len(ids))] for m in ("sne", "random")
    }
    diff = [a - b for a, b in zip(mean["sne"], mean["random"], strict=True)]
    rows = list(csv.DictReader((tmp_path / "rep-by-class.csv").open()))
    got = {(r["by"], r["class"]): r for r in rows}
    for by, pos in (("intention", 0), ("family", 1)):
        classes = sorted({c[pos] for c in CLASSES.values()})
        usable = []
        for c in classes:
            inside = [i for i, sid in enumerate(ids) if CLASSES[sid][pos] == c]
            row = got[(by, c)]
            assert int(row["scenarios"]) == len(inside)
            assert float(row["sne"]) == pytest.approx(_mean([mean["sne"][i] for i in inside]))
            assert float(row["diff"]) == pytest.approx(_mean([diff[i] for i in inside]))
            if len(inside) >= 2:
                d = _normal_interval([diff[i] for i in inside])
                assert float(row["diff_high"]) == pytest.approx(d[2])
                usable.append([diff[i] for i in inside])
        # the class mean: the mean of the usable classes' mean differences, se = sqrt(sum s_c^2 / n_c) / C
        centre = _mean([_mean(v) for v in usable])
        var = sum(sum((x - _mean(v)) ** 2 for x in v) / (len(v) - 1) / len(v) for v in usable)
        half = Z * math.sqrt(var) / len(usable)
        row = got[(by, "class mean")]
        assert float(row["diff"]) == pytest.approx(centre) and float(row["diff_low"]) == pytest.approx(centre - half)
        sne_by_class = [[mean["sne"][i] for i, sid in enumerate(ids) if CLASSES[sid][pos] == c] for c in classes]
        assert float(row["sne"]) == pytest.approx(_mean([_mean(v) for v in sne_by_class if len(v) >= 2]))
    assert len(rows) == 3 + 1 + 3 + 1  # straight, turning_left, u_turn_left; grid, highway, roundabout; two means
    # the single u-turn (and the single roundabout) scenario is left out of its grouping's class mean
    assert "| 100 | reactive | 2 | family | class mean | 6 |" in res.output


def test_sne_vs_random_of_a_trainer_without_complete_pairs_writes_an_empty_table(subset_dir, tmp_path):
    out = tmp_path / "sne-vs-random-il"
    res = runner.invoke(app, ["report", "--mode", "sne-vs-random", str(subset_dir), "--trainer", "il",
                              "--out", str(out)])  # fmt: skip
    assert res.exit_code == 0, res.output
    assert "No (K, agents, seed) has both an SNE and a random run yet." in res.output
    assert res.output.splitlines()[-1] == f"wrote {out}.md"
    assert out.with_suffix(".md").is_file() and not out.with_suffix(".csv").exists()


def test_sne_vs_random_refuses_what_it_cannot_read(subset_dir, tmp_path):
    mode = ["--mode", "sne-vs-random"]
    assert "takes one directory of runs, got 2" in report_error_line([*mode, str(subset_dir), str(subset_dir)])
    empty = tmp_path / "empty"
    empty.mkdir()
    assert "no `ecd eval` runs named eval-ppo-{sne,random}-K-sSEED-{log,reactive}" in report_error_line(
        [*mode, str(empty)]
    )
    assert "not a directory" in report_error_line([*mode, str(tmp_path / "absent")])
    assert "error: " in report_error_line([*mode, str(subset_dir), "--trainer", "sac"])  # not a trainer


def test_the_default_mode_is_compare(robustness_runs):
    plain = runner.invoke(app, ["report", *robustness_runs[1:]])
    compare = runner.invoke(app, ["report", "--mode", "compare", *robustness_runs[1:]])
    assert plain.exit_code == 0 and plain.output == compare.output
    assert "Δ: paired difference to the setting's baseline" in plain.output
