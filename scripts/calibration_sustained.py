"""Does the quickstart's calibration read a burst? Two calibrations, then IL on the calibration's
own procedural store (the same steps: tiny, bicycle, batch 128) for MINUTES, its rate per 15-second
window. A burst shows as calibration rates above every window's; a host whose speed moves, as
windows that drift (docs/quickstart.md, "Is the calibration a burst?").

    .venv/bin/python scripts/calibration_sustained.py [MINUTES] [OUT.json]
"""

from __future__ import annotations

import json
import sys
import tempfile
from pathlib import Path

import numpy as np

from pipeline.workflows.calibrate import IL_BATCH, _Clock, _ingest, calibrate

WINDOW_S = 15.0


def main(minutes: float, out: Path | None) -> dict:
    from pipeline import train_il
    from pipeline.tokens.shards import default_token_dir, write_tokens
    from pipeline.training.il_config import ILConfig, RunControl
    from sim.choices import Dynamics

    result: dict = {"calibrations": []}
    for _ in range(2):
        cal = calibrate("cpu", 64)
        result["calibrations"].append(cal.rates() | {"seconds": cal.seconds})
        print("calibration:", result["calibrations"][-1], flush=True)
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        store, _ = _ingest(root)
        write_tokens(store, "train", Dynamics.BICYCLE, None, default_token_dir(store, "train", Dynamics.BICYCLE, None))
        cfg = ILConfig(Dynamics.BICYCLE, "tiny", lr=5e-4, epochs=10_000, batch_size=IL_BATCH, val_every=0)
        clock = _Clock()
        train_il.run(cfg, RunControl(store, root / "il", max_minutes=minutes), clock)
    t = np.array(clock.times) - clock.start
    dt = np.diff(t)
    windows = []
    for a in np.arange(0.0, t[-1], WINDOW_S):
        inside = (t[1:] >= a) & (t[1:] < a + WINDOW_S)
        if inside.sum() > 2:
            windows.append({"from_s": float(a), "il_samples_per_s": round(float(IL_BATCH / np.median(dt[inside])), 1)})
    result["il_windows"] = windows
    print("IL samples/s per 15 s window:", [w["il_samples_per_s"] for w in windows], flush=True)
    if out is not None:
        out.write_text(json.dumps(result, indent=1))
    return result


if __name__ == "__main__":
    main(float(sys.argv[1]) if len(sys.argv) > 1 else 2.5, Path(sys.argv[2]) if len(sys.argv) > 2 else None)
