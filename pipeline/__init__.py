"""The `ecd` stages. A top-level `pipeline/*.py` is one stage: a frozen `<Stage>Config` and a
`run(config)`; everything else is a subpackage (util, womd, store, synth, viz, bench). Imports
run cli → pipeline → model → sim (tests/test_layers.py)."""
