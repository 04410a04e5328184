"""Small procedural WOMD-format scenarios for test fixtures: the package's generator
(pipeline/synth/procedural.py) with its default road shape (2–3 lanes, curvature up to 1/150 1/m,
300 m, 4–11 vehicles, some of them trucks). They take milliseconds to make (the default data
comes from `ecd synth`, which needs seconds per network)."""

from pipeline.synth.procedural import make_scenario, write_scenarios

__all__ = ["make_scenario", "write_scenarios"]
