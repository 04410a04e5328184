"""What a generated split is made of (`ecd synth --mix`, `--val-mix`): the share of simulation runs
per network family, and caps on the share of scenarios per SDC class (issue 29).

A mix is a stress test of sampling, not a measurement of WOMD (docs/synth.md). Its spec is a
comma-separated list of
- `FAMILY=w`: the family's weight in the run schedule (runs, not scenarios: a run of any family
  gives about the same number of scenarios, so the scenario shares follow up to drops and caps);
- `intention.CLASS<=c` or `manoeuvre.CLASS<=c`: at most the fraction c of the split's scenarios
  has that class (scenarios over the cap are skipped in run order, so the output stays independent
  of `--workers`).

`uniform` (the empty spec) is what ecd always made: runs take the families in turn, every scenario
a run cuts is kept, and the configuration record is unchanged, so data made before mixes existed
stays current and byte-identical.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from pipeline.synth.networks import FAMILIES
from pipeline.synth.scenarios import MANOEUVRES
from pipeline.util.input_error import InputError
from sim.intention import INTENTIONS

LABEL_KINDS = {"intention": INTENTIONS, "manoeuvre": MANOEUVRES}  # the labels a cap can name (the synth summary's)

# Named mixes (docs/synth.md gives the reasons for each number).
NAMED = {
    "uniform": "",
    # Most scenarios straight driving on grids and highways, some families and turns at 1-3 % each.
    "long-tail": "grid=40,highway=40,rural=14,roundabout=3,tjunction=3,"
    "intention.turning_left<=0.015,intention.u_turn_left<=0.02,intention.turning_right<=0.06,"
    "intention.stationary<=0.06,manoeuvre.lane_change<=0.02",
    # A validation split for per-class tables: straight driving capped, so that a split of a few hundred holds
    # tens of every rarer class (capping every class instead leaves families that give one class, highways,
    # almost nothing once it is full)
    "balanced": "intention.straight<=0.3",
}


@dataclass(frozen=True)
class Mix:
    """Run weights per family (empty: the families in turn) and class caps ((kind, class, share), ...)."""

    weights: tuple[tuple[str, float], ...] = ()
    caps: tuple[tuple[str, str, float], ...] = ()

    @property
    def is_uniform(self) -> bool:
        return not self.weights and not self.caps

    def spec(self) -> str:
        """The canonical spec string (what the configuration record holds)."""
        parts = [f"{f}={w:g}" for f, w in self.weights] + [f"{k}.{c}<={s:g}" for k, c, s in self.caps]
        return ",".join(parts)

    def families(self, allowed: tuple[str, ...]) -> tuple[tuple[str, float], ...]:
        """(family, weight) of the schedule: the mix's weights on `allowed`, or `allowed` evenly."""
        if not self.weights:
            return tuple((f, 1.0) for f in allowed)
        chosen = tuple((f, w) for f, w in self.weights if f in allowed and w > 0)
        if not chosen:
            raise InputError(f"--mix gives no weight to any of --families {','.join(allowed)}")
        return chosen

    def limits(self, count: int) -> dict[tuple[str, str], int]:
        """Most scenarios of each capped (kind, class) in a split of `count`."""
        return {(k, c): math.floor(share * count + 1e-9) for k, c, share in self.caps}


def parse_mix(text: str) -> Mix:
    """A named mix or a spec (module docstring); one-line InputError naming the bad item."""
    spec = NAMED.get(text.strip(), text)
    weights: dict[str, float] = {}
    caps: dict[tuple[str, str], float] = {}
    for item in (s.strip() for s in spec.split(",")):
        if not item:
            continue
        if "<=" in item:
            key, _, value = item.partition("<=")
            kind, _, label = key.strip().partition(".")
            if kind not in LABEL_KINDS or label not in LABEL_KINDS[kind]:
                raise InputError(f"--mix {item!r}: a cap names intention.CLASS or manoeuvre.CLASS "
                                 f"(intention: {', '.join(LABEL_KINDS['intention'])}; "
                                 f"manoeuvre: {', '.join(LABEL_KINDS['manoeuvre'])})")  # fmt: skip
            caps[(kind, label)] = _number(item, value, 0.0, 1.0)
        elif "=" in item:
            family, _, value = item.partition("=")
            if family.strip() not in FAMILIES:
                raise InputError(f"--mix {item!r}: unknown family; expected one of {', '.join(FAMILIES)} "
                                 f"(or a named mix: {', '.join(NAMED)})")  # fmt: skip
            weights[family.strip()] = _number(item, value, 0.0, math.inf)
        else:
            raise InputError(f"--mix {item!r}: expected a named mix ({', '.join(NAMED)}), FAMILY=weight or "
                             "intention.CLASS<=share / manoeuvre.CLASS<=share")  # fmt: skip
    if weights and not any(w > 0 for w in weights.values()):
        raise InputError(f"--mix {text!r}: every family weight is 0")
    order = {f: i for i, f in enumerate(FAMILIES)}
    kinds = {(k, c): (i, LABEL_KINDS[k].index(c)) for i, k in enumerate(LABEL_KINDS) for c in LABEL_KINDS[k]}
    return Mix(tuple(sorted(weights.items(), key=lambda fw: order[fw[0]])),
               tuple((k, c, s) for (k, c), s in sorted(caps.items(), key=lambda kv: kinds[kv[0]])))  # fmt: skip


def _number(item: str, value: str, low: float, high: float) -> float:
    try:
        x = float(value)
    except ValueError:
        x = math.nan
    if not low <= x <= high:
        raise InputError(f"--mix {item!r}: {value.strip()!r} is not a number in [{low:g}, {high:g}]")
    return x


def family_schedule(families: tuple[tuple[str, float], ...], runs: int) -> list[str]:
    """The family of runs 0..runs-1: smooth weighted round robin (nginx's), so every prefix of the
    schedule holds each family in about its share. Equal weights take the families in turn."""
    total = sum(w for _, w in families)
    current = [0.0] * len(families)
    out = []
    for _ in range(runs):
        for i, (_, w) in enumerate(families):
            current[i] += w
        best = max(range(len(families)), key=lambda i: (current[i], -i))  # ties: the first family
        current[best] -= total
        out.append(families[best][0])
    return out


def admit(labels: list[dict], limits: dict[tuple[str, str], int], taken: dict[tuple[str, str], int]) -> list[int]:
    """Indices of `labels` (one run's scenarios, in order) that fit under the caps, counting into
    `taken` (the split's kept scenarios per capped class so far)."""
    keep = []
    for i, label in enumerate(labels):
        keys = [(kind, label[kind]) for kind in LABEL_KINDS if (kind, label[kind]) in limits]
        if all(taken.get(key, 0) < limits[key] for key in keys):
            keep.append(i)
            for key in keys:
                taken[key] = taken.get(key, 0) + 1
    return keep
