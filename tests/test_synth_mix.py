"""`ecd synth --mix`: the run schedule per family, the class caps, the spec, and that the uniform
mix leaves data made before mixes existed as it was (issue 29)."""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import pytest
from synthkit import small_synth_config
from typer.testing import CliRunner

from cli import app
from pipeline.synth.generate import SynthConfig, synth, synth_fingerprint
from pipeline.synth.mix import NAMED, admit, family_schedule, parse_mix
from pipeline.synth.networks import FAMILIES
from pipeline.util.input_error import InputError
from pipeline.womd.features import decode_scenario
from pipeline.womd.tfrecord import iter_records

runner = CliRunner()


def test_uniform_is_the_families_in_turn_and_the_record_of_before():
    assert family_schedule(parse_mix("uniform").families(FAMILIES), 400) == [FAMILIES[r % 5] for r in range(400)]
    three = ("rural", "grid", "highway")
    assert family_schedule(parse_mix("").families(three), 7) == [three[r % 3] for r in range(7)]
    default = SynthConfig(out=Path("data/default"), train=160, val=80, seed=0)
    # the fingerprint the default data carried before mixes existed (commit ffde32d): it stays current
    assert "mix" not in default.to_dict() and "val_mix" not in default.to_dict()
    assert synth_fingerprint(default) == "34282e7f51ce97ac"


def test_a_weighted_schedule_holds_every_family_near_its_share_in_every_prefix():
    mix = parse_mix("long-tail")
    weights = dict(mix.families(FAMILIES))
    total = sum(weights.values())
    schedule = family_schedule(mix.families(FAMILIES), 400)
    for n in range(1, 401):
        counts = Counter(schedule[:n])
        for family, w in weights.items():
            assert abs(counts[family] - n * w / total) <= 1.0, (n, family)  # within one run of its share
    assert Counter(schedule)["roundabout"] == 12  # 3 % of 400 runs
    only = parse_mix("grid=1,highway=3").families(FAMILIES)
    assert family_schedule(only, 8) == ["highway", "grid", "highway", "highway"] * 2
    with pytest.raises(InputError, match="no weight"):
        parse_mix("grid=1").families(("highway",))


def test_caps_admit_in_order_until_each_class_is_full():
    labels = [{"intention": i, "manoeuvre": m} for i, m in [
        ("straight", "straight"), ("turning_left", "left_turn"), ("straight", "lane_change"),
        ("turning_left", "left_turn"), ("straight", "straight"), ("turning_left", "stop"),
        ("straight", "lane_change"), ("stationary", "stationary"),
    ]]  # fmt: skip
    mix = parse_mix("intention.turning_left<=0.2,manoeuvre.lane_change<=0.1")
    limits = mix.limits(10)
    assert limits == {("intention", "turning_left"): 2, ("manoeuvre", "lane_change"): 1}
    taken: dict = {}
    # by hand: 0 in; 1 left (1 of 2); 2 lane change (1 of 1); 3 left (2 of 2); 4 in; 5 left: full;
    # 6 lane change: full; 7 in
    assert admit(labels, limits, taken) == [0, 1, 2, 3, 4, 7]
    assert taken == {("intention", "turning_left"): 2, ("manoeuvre", "lane_change"): 1}
    assert admit(labels[:2], limits, taken) == [0]  # the counts carry over from run to run
    both = parse_mix("intention.turning_left<=0.5,manoeuvre.left_turn<=0.1").limits(10)
    # a scenario under two caps needs room under both, and counts against both
    assert admit(labels, both, {}) == [0, 1, 2, 4, 5, 6, 7]


def test_the_spec_is_canonical_and_bad_items_are_one_line():
    assert parse_mix("highway=2, grid=1,intention.straight<=0.5").spec() == "grid=1,highway=2,intention.straight<=0.5"
    assert parse_mix(parse_mix("long-tail").spec()) == parse_mix("long-tail")
    assert parse_mix("uniform").is_uniform and parse_mix("").spec() == ""
    for name in NAMED:
        parse_mix(name)
    for bad, message in [("desert=1", "unknown family"), ("intention.drifting<=0.1", "intention.CLASS"),
                         ("intention.straight<=2", "not a number in"), ("grid=-1", "not a number in"),
                         ("grid=x", "not a number in"), ("lots", "expected a named mix"),
                         ("grid=0,highway=0", "every family weight is 0")]:  # fmt: skip
        with pytest.raises(InputError, match=message):
            parse_mix(bad)
    result = runner.invoke(app, ["synth", "--out", "/tmp/unused-mix", "--mix", "grid=1,intention.zigzag<=0.1"])
    assert result.exit_code == 2 and "intention.zigzag" in result.output and "Traceback" not in result.output


@pytest.mark.slow  # SUMO runs
def test_a_capped_split_keeps_the_runs_first_scenarios_that_fit(tmp_path, synth_dir):
    """One scenario per run (the small fixture's windows): the caps skip exactly the scenarios whose
    class is full, and the written records are the kept ones, in order."""
    plain = json.loads((synth_dir / "summary.json").read_text())["splits"]["train"]["scenarios_list"]
    straight = sum(lab["intention"] == "straight" for lab in plain)
    assert straight >= 2  # the fixture's five runs: what the cap below bites on
    cfg = small_synth_config(tmp_path / "capped", mix="intention.straight<=0.2", val_mix="")
    summary = synth(cfg, workers=1)
    train = summary["splits"]["train"]
    labels = train["scenarios_list"]
    assert len(labels) == 5 and sum(lab["intention"] == "straight" for lab in labels) == 1
    runs_seen = [lab["run"] for lab in labels]
    # the same runs as the uniform data up to where they differ, a straight one only while room is left
    expected, room = [], 1
    for lab in plain + [None] * 50:
        if lab is None or len(expected) == 5:
            break
        if lab["intention"] != "straight" or room:
            room -= lab["intention"] == "straight"
            expected.append(lab["run"])
    assert runs_seen[: len(expected)] == expected
    assert train["mix"] == "intention.straight<=0.2" and train["capped"] >= straight - 1
    ids = [decode_scenario(r, "?").scenario_id for _, r in iter_records(cfg.out / "train.tfrecord")]
    assert ids == [lab["scenario_id"] for lab in labels]
    assert "mix" not in summary["splits"]["val"]  # --val-mix uniform


@pytest.mark.slow  # SUMO runs
def test_caps_that_never_bind_write_the_uniform_bytes(tmp_path, synth_dir):
    cfg = small_synth_config(tmp_path / "loose", mix="intention.straight<=1", val_mix="manoeuvre.stop<=1")
    synth(cfg, workers=1)
    for split in ("train", "val"):
        assert (cfg.out / f"{split}.tfrecord").read_bytes() == (synth_dir / f"{split}.tfrecord").read_bytes()


def test_the_cli_records_each_splits_mix_and_val_mix_defaults_to_mix(monkeypatch, tmp_path):
    from pipeline import synthesize

    seen = []
    monkeypatch.setattr(synthesize, "run", lambda cfg, bars=None: seen.append(cfg.synth) or "")
    base = ["synth", "--out", str(tmp_path / "d")]
    for extra in ([], ["--mix", "long-tail"], ["--mix", "long-tail", "--val-mix", "balanced", "--max-runs", "600"]):
        result = runner.invoke(app, [*base, *extra])
        assert result.exit_code == 0, result.output
    plain, both, split = seen
    assert plain.mix == plain.val_mix == "" and "mix" not in plain.to_dict() and plain.max_runs == 400
    assert both.mix == both.val_mix == parse_mix("long-tail").spec() != ""
    assert split.val_mix == parse_mix("balanced").spec() and split.to_dict()["mix"] == both.mix
    assert split.max_runs == 600 and split.mix_of("val") == parse_mix("balanced")
