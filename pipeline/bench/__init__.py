"""`ecd bench ingest|synth|sim|model|ppo|sample`: throughput benchmarks (results in docs/benchmarks.md)."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import asdict


def in_subprocess(module: str, case) -> dict:
    """`module.run_case(case)` (a dataclass of JSON values) in a fresh Python process, so its peak
    memory and warm caches belong to that case alone; returns the case's result dict."""
    code = (
        f"import json, sys; from {module} import Case, run_case; "
        "print(json.dumps(run_case(Case(**json.loads(sys.argv[1])))))"
    )
    out = subprocess.run([sys.executable, "-c", code, json.dumps(asdict(case))], capture_output=True, text=True)
    if out.returncode != 0:
        raise RuntimeError(f"benchmark case {case} failed:\n{out.stderr[-2000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])
