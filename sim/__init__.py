"""The batched closed-loop simulator (docs/sim.md). The bottom layer: imports nothing of ecd above it."""
