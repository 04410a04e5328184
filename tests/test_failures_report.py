"""`ecd report --mode failures`: the first failure kind of each episode, its shares per intention and family,
the paired differences to a baseline, the scenarios every learned planner fails and the reference passes
(hand-made episodes tables, answers worked out here), its one-line errors, a run on committed results,
the observation tokens of the frames, and the frames of a small evaluation."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import polars as pl
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from clikit import report_error_line
from typer.testing import CliRunner

from cli import app
from pipeline.episodes import failures
from pipeline.util.input_error import InputError
from sim.protocol import primary

runner = CliRunner()
REPO = Path(__file__).resolve().parents[1]
Z = 1.959963984540054  # the 95 % normal quantile
AR = primary("full-episode")


def _episode(
    sid: str,
    planner: str = "il-bicycle:il",
    intention: str = "straight",
    *,
    arrived: bool = True,
    offroad: int = -1,
    collision: int = -1,
    arrival: int | None = None,
    ar: float | None = None,
    shift: tuple[float, float, float] = (0.0, 0.0, 0.0),
    agents: str = "log",
) -> dict:
    """One row of an `ecd eval` episodes table: offroad / collision the step t of the first (-1: never),
    arrival the arrival step (default 40 when arrived), ar the episode's AR[95:75] (default 1 for a clean
    arrival, else 0)."""
    arrival = (40 if arrived else -1) if arrival is None else arrival
    clean = offroad < 0 and collision < 0
    ar = (1.0 if arrived and clean else 0.0) if ar is None else ar
    return {
        "scenario_id": sid, "protocol": "full-episode", "intention": intention, "planner": planner,
        "planner_spec": planner, "dynamics": "bicycle", "agents": agents, "shift_mode": "none", "max_xy": 0.0,
        "max_yaw_deg": 0.0, "seed": 0, "setting": f"{agents}__none", "shift_dx": shift[0], "shift_dy": shift[1],
        "shift_dyaw": shift[2], "arrived": arrived, "offroad": offroad >= 0, "collision": collision >= 0,
        "progress": 0.9, "ar_mean": ar, "ar90": ar >= 0.6, "log_progress": 0.9, "arrival_step": arrival,
        "first_offroad": offroad, "first_collision": collision, "steps": 80,
    }  # fmt: skip


def _frame(rows: list[dict], source: str = "run") -> pl.DataFrame:
    return failures.episode_frame([(source, pa.Table.from_pylist(rows))])


def _write_run(run_dir: Path, rows: list[dict]) -> str:
    """An `ecd eval` output directory: episodes.parquet and a config.json with the store's dataset record."""
    run_dir.mkdir(parents=True)
    pq.write_table(pa.Table.from_pylist(rows), run_dir / "episodes.parquet")
    record = {"capacity": None, "womd_version": None, "roadgraph_points": {"min": 100, "max": 900}}
    (run_dir / "config.json").write_text(json.dumps({"store_dataset": record}))
    return str(run_dir)


def test_the_reference_planners_are_the_simulators():
    from sim.planners import REFERENCE_PLANNERS

    assert tuple(REFERENCE_PLANNERS) == failures.REFERENCE_PLANNERS  # the built-in ones, by name


# ------------------------------------------------------------------------------------ first failures

KIND_CASES = [  # (episode, its first failure kind, that kind's step)
    (_episode("synth-val-grid-0000-00-0", offroad=30, arrived=False), "offroad", 30),
    (_episode("synth-val-highway-0001-00-0", collision=25, arrived=False), "collision", 25),
    (_episode("a", offroad=20, collision=35, arrived=False), "offroad", 20),
    (_episode("b", offroad=50, collision=35, arrived=False), "collision", 35),
    (_episode("c", offroad=33, collision=33, arrived=False), "offroad", 33),  # at one step: offroad
    (_episode("d", offroad=60, arrival=45), "offroad after arrival", 60),
    (_episode("e", offroad=70, collision=52, arrival=45), "collision after arrival", 52),
    (_episode("f", offroad=45, arrival=45), "offroad", 45),  # not after: at the arrival step
    (_episode("g", offroad=30, collision=50, arrival=40), "offroad", 30),  # before arrival, a collision after
    (_episode("h", arrived=False), "low progress", -1),
    (_episode("i"), "ok", -1),
]


def test_first_failure_kinds_follow_the_rule():
    df = _frame([row for row, _, _ in KIND_CASES])
    assert df["failure"].to_list() == [kind for _, kind, _ in KIND_CASES]
    assert df["failure_step"].to_list() == [step for _, _, step in KIND_CASES]
    assert df["family"].to_list()[:3] == ["grid", "highway", "other"]  # ids of no family: other
    assert set(df["failure"].to_list()) <= set(failures.KINDS)


def test_shares_per_intention_and_family():
    rows = [
        _episode("synth-val-grid-0000-00-0", intention="turning_right", offroad=30, arrived=False),
        _episode("synth-val-grid-0000-00-1", intention="turning_right", offroad=60, arrival=40),
        _episode("synth-val-grid-0000-00-2", intention="turning_right", collision=20, offroad=25, arrived=False),
        _episode("synth-val-rural-0000-00-0", intention="turning_right"),
        _episode("synth-val-rural-0000-00-1", intention="straight", arrived=False, ar=0.4),
        _episode("synth-val-rural-0000-00-2", intention="straight", ar=0.8),
    ]
    df = _frame(rows + [{**r, "planner": "idm"} for r in rows[3:]])
    by = {(r["planner"], r["class"]): r for r in failures.class_rows(df, "intention", AR)}
    assert [k for k in by if k[0] == "il-bicycle:il"] == [("il-bicycle:il", c) for c in ("all", "straight",
                                                                                        "turning_right")]  # fmt: skip
    right = by[("il-bicycle:il", "turning_right")]
    assert right["episodes"] == 4 and right["by"] == "intention"
    assert right["AR[95:75]"] == pytest.approx(25.0) and right["OR"] == pytest.approx(75.0)
    assert right["CR"] == pytest.approx(25.0)
    expected = {"offroad": 25.0, "collision": 25.0, "offroad after arrival": 25.0, "collision after arrival": 0.0,
                "low progress": 0.0, "ok": 25.0}  # fmt: skip
    assert {k: right[k] for k in failures.KINDS} == pytest.approx(expected)
    every = by[("il-bicycle:il", "all")]
    assert every["episodes"] == 6 and every["AR[95:75]"] == pytest.approx(100 * (1 + 0.4 + 0.8) / 6)
    assert every["low progress"] == pytest.approx(100 / 6) and every["ok"] == pytest.approx(200 / 6)
    assert sum(every[k] for k in failures.KINDS) == pytest.approx(100.0)
    assert by[("idm", "all")]["episodes"] == 3
    family = {(r["planner"], r["class"]): r for r in failures.class_rows(df, "family", AR)}
    assert family[("il-bicycle:il", "grid")]["episodes"] == 3 and family[("il-bicycle:il", "grid")]["ok"] == 0.0
    assert family[("il-bicycle:il", "rural")]["ok"] == pytest.approx(200 / 3)


def test_paired_difference_per_intention_is_the_mean_of_per_scenario_differences():
    rng = np.random.default_rng(5)
    n = 40
    ids = [f"s{i:02d}" for i in range(n)]
    classes = rng.choice(["straight", "turning_left", "turning_right"], n)
    base, other = (rng.integers(0, 6, n) / 5 for _ in range(2))
    rows = [_episode(sid, "il-bicycle:il", c, ar=float(v)) for sid, c, v in zip(ids, classes, base, strict=True)]
    rows += [
        _episode(sid, "ppo-bicycle:ppo", c, ar=float(v))
        for sid, c, v in list(zip(ids, classes, other, strict=True))[::-1]
    ]  # another order: paired by id
    rows.append(_episode("only-ppo", "ppo-bicycle:ppo", ar=1.0))  # not in the baseline's run: left out
    paired, notes = failures.paired_rows(_frame(rows), AR)
    assert notes == [] and [r["intention"] for r in paired] == ["all", "straight", "turning_left", "turning_right"]
    for r in paired:
        keep = np.ones(n, bool) if r["intention"] == "all" else classes == r["intention"]
        d = 100 * (other[keep] - base[keep])
        half = Z * d.std(ddof=1) / math.sqrt(d.size)
        assert r["paired"] == keep.sum() and r["planner"] == "ppo-bicycle:ppo" and r["baseline"] == "il-bicycle:il"
        assert (r["diff"], r["diff_low"], r["diff_high"]) == pytest.approx((d.mean(), d.mean() - half,
                                                                            d.mean() + half))  # fmt: skip
        assert r["value"] == pytest.approx(100 * other[keep].mean())
    # --baseline picks the other one; a shift that differs on one scenario refuses the pair
    again, _ = failures.paired_rows(_frame(rows), AR, "ppo")
    assert again[0]["baseline"] == "ppo-bicycle:ppo" and again[0]["diff"] == pytest.approx(-paired[0]["diff"])
    rows[-2] = {**rows[-2], "shift_dx": 0.5}
    with pytest.raises(InputError, match="faced different shifts"):
        failures.paired_rows(_frame(rows), AR)


def test_scenarios_every_learned_planner_fails_and_the_reference_passes():
    outcomes = {  # scenario -> (il, ppo, idm) as (offroad step, collision step, arrived)
        "s1": ((30, -1, False), (-1, 40, False), (-1, -1, True)),  # both fail, idm passes: listed
        "s2": ((30, -1, False), (-1, -1, True), (-1, -1, True)),  # ppo passes
        "s3": ((-1, -1, False), (60, -1, True), (-1, -1, True)),  # low progress and offroad after arrival: listed
        "s4": ((30, -1, False), (30, -1, False), (-1, -1, False)),  # idm fails too
        "s5": ((30, -1, False), None, (-1, -1, True)),  # ppo has no episode of it
    }
    rows = []
    for sid, runs in outcomes.items():
        for planner, outcome in zip(("il-bicycle:il", "ppo-bicycle:ppo", "idm"), runs, strict=True):
            if outcome is not None:
                off, hit, arrived = outcome
                rows.append(_episode(sid, planner, offroad=off, collision=hit, arrived=arrived))
    rows += [{**r, "planner": "constant-velocity"} for r in rows if r["planner"] == "idm"]  # a reference: not held
    df = _frame(rows)
    failed, counts = failures.reference_passes(df, failures.reference_groups(df, None))
    listed = {(r["scenario_id"], r["label"]): (r["failure"], r["failure_step"]) for r in failed.to_dicts()}
    assert listed == {("s1", "il-bicycle:il"): ("offroad", 30), ("s1", "ppo-bicycle:ppo"): ("collision", 40),
                      ("s3", "il-bicycle:il"): ("low progress", -1),
                      ("s3", "ppo-bicycle:ppo"): ("offroad after arrival", 60)}  # fmt: skip
    c = counts.to_dicts()[0]
    assert (c["reference"], c["planners"], c["shared"], c["listed"]) == ("idm", 2, 4, 2)
    from pipeline.util.document import to_markdown

    text = to_markdown(failures.reference_blocks(failed, counts), Path("."))
    assert "| s1 | straight | other | offroad @ t=30 | collision @ t=40 |" in text
    assert "| s3 | straight | other | low progress | offroad after arrival @ t=60 |" in text
    assert "2 of the 4 scenarios that idm and all 2 non-reference planners hold" in text
    # with constant-velocity as the reference, s4 is passed by nobody either; s2 still passed by ppo
    other, _ = failures.reference_passes(df, failures.reference_groups(df, "constant-velocity"))
    assert sorted(set(other["scenario_id"].to_list())) == ["s1", "s3"]
    assert failures.reference_groups(_frame([r for r in rows if r["planner"] != "idm"]), None).is_empty()


def test_frames_pick_the_first_episode_of_the_largest_classes():
    rows = [_episode("a", intention="straight", offroad=30, arrived=False),
            _episode("b", intention="turning_right", collision=20, arrived=False),
            _episode("c", intention="straight", offroad=31, arrived=False),
            _episode("d", intention="straight", arrived=False),
            _episode("e", intention="straight"),
            _episode("a", "idm", offroad=30, arrived=False)]  # fmt: skip
    picks = failures.frame_picks(_frame(rows), 2)
    assert picks.select("scenario_id", "failure", "size").rows() == [("a", "offroad", 2), ("d", "low progress", 1)]
    assert failures.frame_picks(_frame(rows), 0).is_empty()


def test_labels_tell_apart_planners_of_several_runs_and_dynamics():
    rows = [_episode("a"), _episode("b")]
    df = failures.episode_frame([("r1", pa.Table.from_pylist(rows)), ("r2", pa.Table.from_pylist(rows)),
                                 ("r3", pa.Table.from_pylist([{**r, "planner": "idm"} for r in rows])),
                                 ("r4", pa.Table.from_pylist([{**r, "planner": "idm", "dynamics": "delta"}
                                                              for r in rows]))])  # fmt: skip
    assert failures.row_groups(df)["label"].to_list() == ["il-bicycle:il (r1)", "il-bicycle:il (r2)", "idm-bicycle",
                                                          "idm-delta"]  # fmt: skip
    with pytest.raises(InputError, match="2 episodes of scenario 'a'"):
        _frame(rows + rows)
    with pytest.raises(InputError, match="without column 'first_offroad'"):
        failures.episode_frame([("old", pa.Table.from_pylist([{k: v for k, v in rows[0].items()
                                                                if k != "first_offroad"}]))])  # fmt: skip


# ------------------------------------------------------------------------------------------- the CLI


@pytest.fixture
def two_runs(tmp_path) -> list[str]:
    il = [_episode("s1", offroad=30, arrived=False), _episode("s2"), _episode("s3", arrived=False)]
    ref = [{**r, "planner": p, "first_offroad": -1, "offroad": False, "arrived": True, "ar_mean": 1.0}
           for p in ("idm", "constant-velocity") for r in il]  # fmt: skip
    return [_write_run(tmp_path / "il", il), _write_run(tmp_path / "ref", ref)]


def test_unknown_planner_names_are_one_line_naming_the_runs_planners(two_runs):
    for option in ("--baseline", "--reference"):
        line = report_error_line(["--mode", "failures", *two_runs, option, "magic", "--render", "0"])
        assert f"{option} 'magic' matches no planner" in line
        assert two_runs[0] in line and "il-bicycle:il, idm, constant-velocity" in line
    line = report_error_line([*two_runs, "--reference", "idm"])
    assert "--reference applies to --mode failures" in line
    res = runner.invoke(app, ["report", "--mode", "failures", *two_runs, "--render", "-1"])
    assert res.exit_code == 2 and "Traceback" not in res.output


def test_the_report_is_written_as_markdown_csv_and_html(two_runs, tmp_path):
    out = tmp_path / "tables" / "fail"
    res = runner.invoke(app, ["report", "--mode", "failures", *two_runs, "--out", str(out), "--render", "0"])
    assert res.exit_code == 0, res.output
    assert res.output.strip().splitlines()[-1] == f"wrote {out}.md and {out}.csv and {out}.html"
    md = (tmp_path / "tables" / "fail.md").read_text()
    for heading in (
        "By intention",
        "By scenario family",
        "Paired against the baseline",
        "Failed by every learned planner, passed by the reference",
        "Frames of first failures",
    ):
        assert f"## {heading}" in md, heading
    assert "| s1 | straight | other | offroad @ t=30 |" in md and "No frames (--render 0)." in md
    page = (tmp_path / "tables" / "fail.html").read_text()
    assert page.startswith("<!doctype html>") and "<td>offroad @ t=30</td>" in page
    rows = list(csv.DictReader((tmp_path / "tables" / "fail.csv").open()))
    assert [(r["planner"], r["class"]) for r in rows][:2] == [("il-bicycle:il", "all"), ("il-bicycle:il", "straight")]
    assert float(rows[0]["low progress"]) == pytest.approx(100 / 3)
    # printed without --out: the same tables, no frames
    res = runner.invoke(app, ["report", "--mode", "failures", *two_runs])
    assert res.exit_code == 0 and "Frames are drawn with --out only" in res.output


def test_on_the_committed_il_bicycle_run_against_the_reference_planners(tmp_path):
    runs = [str(REPO / "results/il-fast/eval-il-bicycle-fast-log"), str(REPO / "results/ppo-levers/val-ref-log")]
    out = tmp_path / "fail"
    res = runner.invoke(app, ["report", "--mode", "failures", *runs, "--out", str(out), "--render", "0"])
    assert res.exit_code == 0, res.output
    rows = {(r["planner"], r["class"]): r for r in csv.DictReader(out.with_suffix(".csv").open())}
    right = rows[("il-bicycle:il-bicycle-fast", "turning_right")]
    assert int(right["episodes"]) == 28
    assert float(right["OR"]) == pytest.approx(100 * 15 / 28)  # 53.6 %: left the road at some step
    assert float(right["offroad"]) == pytest.approx(100 * 9 / 28)  # first, before arriving
    assert float(right["offroad after arrival"]) == pytest.approx(100 * 4 / 28)
    assert float(rows[("il-bicycle:il-bicycle-fast", "all")]["AR[95:75]"]) == pytest.approx(69.5, abs=0.05)
    md = out.with_suffix(".md").read_text()
    assert "Setting log/log__none: 45 of the 200 scenarios that idm and the non-reference planner hold" in md
    assert "| idm | il-bicycle:il-bicycle-fast | log__none | turning_right | 28 | 86.4 | 34.3 | +52.1 [" in md


def test_the_quickstart_table_per_intention(tmp_path):
    from pipeline.util.document import to_markdown
    from pipeline.workflows.quickstart_report import intention_blocks

    rows = [_episode("a", "il-bicycle:il-bicycle", offroad=30, arrived=False), _episode("b", "il-bicycle:il-bicycle"),
            _episode("c", "il-bicycle:il-bicycle", "turning_left", ar=0.6)]  # fmt: skip
    rows += [{**r, "planner": "idm", "offroad": False, "first_offroad": -1} for r in rows]
    text = to_markdown(intention_blocks(Path(_write_run(tmp_path / "reactive", rows))), tmp_path)
    assert "| planner | all (3) | straight (2) | turning_left (1) |" in text
    assert "| IDM | 53.3 / 0.0 | 50.0 / 0.0 | 60.0 / 0.0 |" in text
    assert "| IL-bicycle | 53.3 / 33.3 | 50.0 / 50.0 | 60.0 / 0.0 |" in text
    assert text.index("| IDM |") < text.index("| IL-bicycle |")  # the quickstart's planner order
    assert intention_blocks(None) == []


# ------------------------------------------------------------------------------------------- frames


def test_tokens_go_back_to_the_world_with_the_sdc_pose():
    import torch

    from pipeline.viz.failure_frames import token_corners

    values = torch.tensor([[0.0, 1.0, 0.0, 2.0, 4.0, 0.0, 0.0],  # route: 1 m ahead, 2 m wide, 4 m long
                           [2.0, 0.0, -3.0, 1.0, 2.0, math.pi / 2, 0.0],  # agent: 3 m to the right, across
                           [1.0, 9.0, 9.0, 1.0, 1.0, 0.0, 0.0]])  # padding  # fmt: skip
    corners = token_corners(values, torch.tensor([True, True, False]), torch.tensor([10.0, 5.0, math.pi / 2]))
    route, agent = corners["route"][0], corners["agent"][0]
    assert route.mean(0) == pytest.approx([10.0, 6.0]) and np.ptp(route, 0) == pytest.approx([2.0, 4.0])
    assert agent.mean(0) == pytest.approx([13.0, 5.0]) and np.ptp(agent, 0) == pytest.approx([2.0, 1.0])
    assert corners["road"].shape == (0, 4, 2)


def test_the_observing_planner_keeps_what_observe_gives_and_acts_the_same(procedural_store):
    import torch

    from model.tokens import TokenLayout, observe
    from pipeline.store.loader import ScenarioStore
    from pipeline.viz.failure_frames import ObservingPlanner
    from sim.closed_loop import rollout
    from sim.config import SimConfig
    from sim.env import Simulator
    from sim.planners import ConstantVelocityPlanner

    store = ScenarioStore(procedural_store)
    sc = store.load("val", store.ids("val")[:3])
    layout, cv = TokenLayout(), ConstantVelocityPlanner()
    steps = torch.tensor([[12, 20], [15, 15], [30, 31]])
    watched = ObservingPlanner(cv, layout, steps)
    plain, seen = rollout(Simulator(sc, SimConfig()), cv), rollout(Simulator(sc, SimConfig()), watched)
    assert torch.equal(plain.final.offroad, seen.final.offroad) and torch.equal(plain.final.xyz, seen.final.xyz)
    assert sorted(watched.seen) == [(0, 12), (0, 20), (1, 15), (2, 30), (2, 31)]
    sim = Simulator(sc, SimConfig())
    state = sim.reset()
    while int(state.t[0]) < 20:
        state, _ = sim.step(state, cv.act(sim, state))
    tok = observe(sim, state, layout)
    values, mask, pose = watched.seen[(0, 20)]
    assert torch.equal(mask, tok.mask[0]) and torch.equal(values, tok.values[0])
    sdc = int(sim.sdc[0])
    assert pose.tolist() == pytest.approx([*state.xyz[0, sdc, :2].tolist(), float(state.yaw[0, sdc])])


@pytest.mark.slow  # an evaluation and its re-simulation: seconds
def test_frames_of_a_small_evaluation(procedural_store, il_checkpoint, tmp_path):
    ev = tmp_path / "ev"
    res = runner.invoke(app, ["eval", "--store", str(procedural_store), "--split", "val", "--planners",
                              f"{il_checkpoint},idm", "--out", str(ev), "--device", "cpu"])  # fmt: skip
    assert res.exit_code == 0, res.output
    out = tmp_path / "rep" / "fail"
    res = runner.invoke(app, ["report", "--mode", "failures", str(ev), "--render", "2", "--out", str(out)])
    assert res.exit_code == 0, res.output
    episodes = _frame(pq.read_table(ev / "episodes.parquet").to_pylist())
    classes = episodes.filter((pl.col("planner") != "idm") & (pl.col("failure") != "ok"))
    expected = min(2, classes.select("intention", "failure").unique().height)
    assert expected > 0  # an untrained planner fails
    frames = sorted((tmp_path / "rep" / "fail-frames").glob("*.png"))
    assert len(frames) == expected
    md = out.with_suffix(".md").read_text()
    assert all(f"](fail-frames/{p.name})" in md for p in frames)
    page = out.with_suffix(".html").read_text()
    assert page.count("data:image/png;base64,") == expected
    assert res.output.strip().endswith(f"({expected} frames in {tmp_path / 'rep' / 'fail-frames'})")
    # a store that is not there any more: the tables, and a line instead of the frames
    config = json.loads((ev / "config.json").read_text())
    (ev / "config.json").write_text(json.dumps(config | {"store": str(tmp_path / "gone")}))
    res = runner.invoke(app, ["report", "--mode", "failures", str(ev), "--render", "1", "--out", str(out)])
    assert res.exit_code == 0 and f"Frames of {ev} not drawn:" in res.output, res.output
