"""Closed-loop episodes: settings and planner specs (settings), running them (run), their summaries and
tables (tables). Used by `ecd eval`, the trainers' validation, `ecd merge`, `ecd report` and `ecd render`."""
