"""The record formats `ecd ingest` reads: a registry, told apart by content, one record at a time.

A format is a `RecordFormat`: its name (counted per split in the store's dataset record), a test
of a record's bytes, a decoder to `WomdScenario`, and the roadgraph capacity its scenarios are
fitted to when the store sets none. The registry checks formats by priority (lowest first); the
tf.Example format accepts any record and comes last, so a record no other format claims is read
as a tf.Example (whose decoder names the field that is wrong).

A new format joins by one module that calls `register(RecordFormat(...))`: imported by the code
that uses it, or named in its package's entry points (group `ecd.record_formats`, loaded on the
first lookup), e.g. in pyproject.toml:

    [project.entry-points."ecd.record_formats"]
    my_format = "my_package.my_format"

Built in: `scenario` (WOMD's Scenario proto, pipeline/womd/scenario_proto.py) and `tf_example`
(WOMD's tf.Example, pipeline/womd/features.py). tests/test_record_formats.py adds a third.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from pipeline.util.input_error import InputError
from pipeline.womd.capacity import SCENARIO_DEFAULT_CAPACITY, fit_roadgraph
from pipeline.womd.features import WomdScenario, decode_scenario
from pipeline.womd.scenario_proto import decode_scenario_proto, is_scenario_proto
from sim.registry import Registry

ENTRY_POINTS = "ecd.record_formats"


@dataclass(frozen=True)
class RecordFormat:
    name: str  # as the store's dataset record counts it ("tf_example", "scenario")
    detect: Callable[[bytes], bool]  # whether a record's bytes are in this format
    decode: Callable[[bytes, str], WomdScenario]  # (record, fallback scenario id) -> scenario; InputError if bad
    capacity: int | None = None  # roadgraph points its scenarios are fitted to when the store sets none (None: kept)
    priority: int = 0  # formats are tried lowest first


FORMATS = Registry("record format", ENTRY_POINTS)  # by name


def register(fmt: RecordFormat) -> RecordFormat:
    """Add a format (a name registered twice is refused: two modules would disagree on it)."""
    return FORMATS.add(fmt.name, fmt)


def formats() -> list[RecordFormat]:
    """The registered formats in the order records are tested (the entry points' loaded first)."""
    return sorted(FORMATS.load().values(), key=lambda f: f.priority)


def format_of(data: bytes) -> RecordFormat:
    for fmt in formats():
        if fmt.detect(data):
            return fmt
    raise InputError("no registered record format reads this record", feature="record")


def decode_record(data: bytes, fallback_id: str, roadgraph_points: int | None) -> tuple[WomdScenario, str]:
    """A record of any registered format -> (its scenario fitted to the store's roadgraph capacity,
    or else to the format's own; the format's name)."""
    fmt = format_of(data)
    scenario = fmt.decode(data, fallback_id)
    capacity = roadgraph_points or fmt.capacity
    return (fit_roadgraph(scenario, capacity) if capacity else scenario), fmt.name


register(RecordFormat("scenario", is_scenario_proto, decode_scenario_proto, SCENARIO_DEFAULT_CAPACITY, priority=0))
register(RecordFormat("tf_example", lambda data: True, decode_scenario, None, priority=100))  # the fallback
