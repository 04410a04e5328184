"""The corrective replays' configuration (pipeline/tokens/shards.py writes them); no torch here, so
that configurations can name it."""

from __future__ import annotations

from dataclasses import asdict, dataclass

from pipeline.util.input_error import InputError
from sim.option_field import opt


@dataclass(frozen=True)
class Replays:
    """Corrective replays per scenario (pipeline/tokens/shards.py); count 0: the log alone."""

    count: int = opt(0, "Corrective replays per scenario: the tracker with noise, labelled by the tracker.", min=0)
    sigma_accel: float = opt(0.5, "The noise's standard deviation on the acceleration [m/s²].")
    sigma_curvature: float = opt(0.02, "The noise's standard deviation on the curvature [1/m].")
    rho: float = opt(0.9, "The noise's correlation from one step to the next.", min=0.0, max=0.999)
    max_error: float = opt(2.5, "Rows kept while the SDC is within this distance of its logged path [m].")
    seed: int = opt(0, "Seed of the replays' noise.")
    lead_max: int = opt(0, "Each replay's clock runs ahead of the log's by 0..N steps (an early arrival; drawn per "
                        "scenario).", min=0)  # fmt: skip
    stop_decel: float = opt(0.0, "> 0: the tracker stands at the route's end, braking at this [m/s²] "
                            "(sim/tracker.py TrackerGains).", min=0.0)  # fmt: skip
    stop_ahead: bool = opt(False, "With stop-decel: brake before the end so as to stand there, not from it on.")
    # Closed-loop data aggregation (DAgger): `driven` more replays per scenario driven by the bicycle IL
    # checkpoint `driver` (plus the same noise) instead of the tracker, their states labelled by the tracker
    driven: int = opt(0, "DAgger: more replays per scenario driven by --replays.driver (with the same noise), "
                      "labelled by the tracker.", min=0)  # fmt: skip
    driver: str = opt("", "The bicycle IL checkpoint folder that drives the driven replays.")

    def __post_init__(self) -> None:
        if self.count < 0 or not 0.0 <= self.rho < 1.0 or self.max_error <= 0 or self.lead_max < 0:
            raise InputError(f"replays: need count >= 0, 0 <= rho < 1, max_error > 0, lead_max >= 0 (got {self})")
        if self.stop_decel < 0 or (self.stop_ahead and not self.stop_decel):
            raise InputError(f"replays: need stop_decel >= 0, and > 0 for stop_ahead (got {self.stop_decel})")
        if self.driven < 0 or bool(self.driven) != bool(self.driver):
            raise InputError(f"replays: driven replays need a driver checkpoint and a driver needs driven >= 1 "
                             f"(got driven={self.driven}, driver={self.driver!r})")  # fmt: skip

    @property
    def total(self) -> int:
        """Replays per scenario: the tracker's, then the driver's."""
        return self.count + self.driven

    def to_dict(self) -> dict:
        """The fields, without those at their defaults that older records lack (lead_max, stop_decel,
        stop_ahead, driven, driver: the records made before they existed stay the same)."""
        out = asdict(self)
        for name in ("lead_max", "stop_decel", "stop_ahead", "driven", "driver"):
            if not out[name]:
                del out[name]
        return out


NO_REPLAYS = Replays()  # the log alone
