"""Shared helpers of the stages: errors, atomic writes, the output-folder rule, provenance, stats, parsing."""
