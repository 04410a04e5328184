"""The corrective replays' configuration (pipeline/tokens/shards.py writes them); no torch here, so
that configurations can name it."""

from __future__ import annotations

from dataclasses import asdict, dataclass

from pipeline.util.input_error import InputError


@dataclass(frozen=True)
class Replays:
    """Corrective replays per scenario (pipeline/tokens/shards.py); count 0: the log alone."""

    count: int = 0
    sigma_accel: float = 0.5  # m/s², the noise's standard deviation on the acceleration
    sigma_curvature: float = 0.02  # 1/m, on the curvature
    rho: float = 0.9  # the noise's correlation from one step to the next
    max_error: float = 2.5  # m: rows kept while the SDC is within this distance of its logged path
    seed: int = 0
    lead_max: int = 0  # steps: each replay's clock runs ahead of the log's by 0..lead_max (drawn per scenario)
    stop_decel: float = 0.0  # m/s²: > 0, the tracker stands at the route's end (sim/tracker.py TrackerGains)
    stop_ahead: bool = False  # with stop_decel: it brakes before the end so as to stand there (TrackerGains)
    # Closed-loop data aggregation (DAgger): `driven` more replays per scenario driven by the bicycle IL
    # checkpoint `driver` (plus the same noise) instead of the tracker, their states labelled by the tracker
    driven: int = 0
    driver: str = ""  # the checkpoint folder ("": none)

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
