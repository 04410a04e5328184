"""PPO killed with SIGKILL resumes to the same weights: a real kill of `ecd train ppo` (a separate
process) mid-iteration (in a rollout step, in an optimiser step) and mid-checkpoint (while
model.pt or trainer.pt is half written, and between the two renames that put a new checkpoint in
place of the old one), then `--resume`, ends with the weights (summary.json's weights_sha256),
iterations.csv (less the timing columns), validation.csv and RUN/best of an uninterrupted run.

The kills land at known points: the run goes through a small wrapper (written to tmp_path) that
patches one call inside the trainer to SIGKILL its own process there, then runs `cli.app()`.
One test kills the plain `python -m cli` from outside, wherever the run happens to be.
"""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from model.checkpoint import load_model

REPO = Path(__file__).resolve().parents[1]
TIMING = ("sps_rollout", "sps_update", "sps")
ROLLOUT, UPDATES = 8, 3  # steps per slot per iteration; optimiser steps per iteration (48 samples / 16)
ITERATIONS = 6

# Patches one call of the trainer to SIGKILL this process at its AT-th call, then runs the CLI.
_WRAPPER = """
import os, signal, sys
import torch
what, at = sys.argv[1], int(sys.argv[2])
calls = [0]

def due():
    calls[0] += 1
    return calls[0] == at

def die():
    os.kill(os.getpid(), signal.SIGKILL)

if what == "rollout-step":  # in the rollout, before the AT-th simulator step
    from pipeline.training import ppo_envs
    real_step = ppo_envs.TrainingEnvs.step
    def step(self, action):
        if due():
            die()
        return real_step(self, action)
    ppo_envs.TrainingEnvs.step = step
elif what == "optimiser-step":  # in the update, half-way through the AT-th Adam step
    real_adam = torch.optim.Adam.step
    def adam_step(self, *args, **kwargs):
        if due():
            self.param_groups[0]["params"][0].data.add_(1.0)  # a half-applied step, in memory only
            die()
        return real_adam(self, *args, **kwargs)
    torch.optim.Adam.step = adam_step
elif what in ("model.pt", "trainer.pt"):  # the AT-th RUN/checkpoint's file half written
    real_save = torch.save
    def save(obj, f, *args, **kwargs):
        f = str(f)
        if os.path.basename(f) == what and os.path.basename(os.path.dirname(f)).startswith(".checkpoint.") and due():
            with open(f, "wb") as out:
                out.write(b"PK half a file")
            die()
        return real_save(obj, f, *args, **kwargs)
    torch.save = save
elif what == "swap":  # the AT-th new checkpoint: the old one moved aside, the new one not yet in place
    real_replace = os.replace
    def replace(src, dst, *args, **kwargs):
        real_replace(src, dst, *args, **kwargs)
        if os.path.basename(str(src)) == "checkpoint" and os.path.basename(str(dst)) == ".checkpoint.old" and due():
            die()
    os.replace = replace
else:
    raise SystemExit(f"unknown kill point {what}")

from cli import app
sys.argv = ["ecd", *sys.argv[3:]]
app()
"""


def _env() -> dict:
    return {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}


def _args(store: Path, init: Path, out: Path, *extra: str) -> list[str]:
    return ["train", "ppo", "--store", str(store), "--init", str(init), "--out", str(out), "--num-envs", "6",
            "--rollout-steps", str(ROLLOUT), "--minibatch-size", "16", "--total-steps", str(6 * ROLLOUT * ITERATIONS),
            "--val-limit", "2", "--val-every", "2", "--checkpoint-every", "1", "--value-warmup", "1",
            "--train-agents", "reactive", "--device", "cpu", *extra]  # fmt: skip


def _cli(args: list[str]) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "cli", *args], capture_output=True, text=True, env=_env(),
                          cwd=REPO, timeout=300)  # fmt: skip


def _killed(tmp_path: Path, what: str, at: int, args: list[str]) -> None:
    wrapper = tmp_path / "killing.py"
    wrapper.write_text(_WRAPPER)
    proc = subprocess.run([sys.executable, str(wrapper), what, str(at), *args], capture_output=True, text=True,
                          env=_env(), cwd=tmp_path, timeout=300)  # fmt: skip
    assert proc.returncode == -signal.SIGKILL, proc.stderr[-3000:]


def _rows(path: Path) -> list[dict]:
    return list(csv.DictReader(path.open())) if path.is_file() else []


def _strip(rows: list[dict]) -> list[dict]:
    return [{k: v for k, v in r.items() if k not in TIMING} for r in rows]


def _weights(path: Path) -> dict:
    return load_model(path)[0].state_dict()


@pytest.fixture(scope="module")
def straight(procedural_store, il_checkpoint, tmp_path_factory) -> Path:
    """The uninterrupted run, in a process of its own like the others."""
    out = tmp_path_factory.mktemp("ppo") / "straight"
    res = _cli(_args(procedural_store, il_checkpoint, out))
    assert res.returncode == 0, res.stderr[-3000:]
    assert json.loads((out / "summary.json").read_text())["iterations"] == ITERATIONS
    return out


def _resume_and_compare(straight: Path, run: Path, args: list[str], kept: int) -> None:
    """Resume the killed `run`; it must end as `straight` did, continuing from its checkpoint of
    iteration `kept` (those rows of iterations.csv, timing included, are the killed run's own)."""
    assert not (run / "summary.json").exists()
    before = _rows(run / "iterations.csv")
    res = _cli([*args, "--resume"])
    assert res.returncode == 0, res.stderr[-3000:]
    a, b = (json.loads((d / "summary.json").read_text()) for d in (straight, run))
    assert b["iterations"] == ITERATIONS and a["weights_sha256"] == b["weights_sha256"]
    after = _rows(run / "iterations.csv")
    assert _strip(after) == _strip(_rows(straight / "iterations.csv"))
    assert after[:kept] == before[:kept]  # resumed from iteration `kept`, not started over
    assert _rows(run / "validation.csv") == _rows(straight / "validation.csv")
    for name in ("checkpoint", "best"):
        x, y = _weights(straight / name), _weights(run / name)
        assert x.keys() == y.keys() and all(torch.equal(x[k], y[k]) for k in x), name
    leftovers = [p.name for p in run.iterdir() if p.name.startswith((".checkpoint.", ".best."))]
    assert not leftovers, leftovers


@pytest.mark.slow
@pytest.mark.parametrize(
    ("what", "at", "kept"),
    [
        ("rollout-step", 2 * ROLLOUT + 5, 2),  # iteration 3's rollout, its 5th step
        ("optimiser-step", 3 * UPDATES + 2, 3),  # iteration 4's update, its 2nd minibatch
    ],
)
def test_killed_mid_iteration_resumes_to_the_same_weights(
    procedural_store, il_checkpoint, straight, tmp_path, what, at, kept
):
    run = tmp_path / "run"
    args = _args(procedural_store, il_checkpoint, run)
    _killed(tmp_path, what, at, args)
    assert json.loads((run / "checkpoint" / "config.json").read_text())["iteration"] == kept
    assert len(_rows(run / "iterations.csv")) == kept
    _resume_and_compare(straight, run, args, kept)


@pytest.mark.slow
@pytest.mark.parametrize(("what", "at"), [("model.pt", 4), ("trainer.pt", 4), ("swap", 3)])  # save 1 swaps nothing
def test_killed_mid_checkpoint_resumes_to_the_same_weights(
    procedural_store, il_checkpoint, straight, tmp_path, what, at
):
    run = tmp_path / "run"
    args = _args(procedural_store, il_checkpoint, run)
    _killed(tmp_path, what, at, args)  # while writing the checkpoint of iteration 4 (iteration 3's is in place)
    assert len(_rows(run / "iterations.csv")) == 4  # its row was logged before the checkpoint
    assert [p for p in run.iterdir() if p.name.startswith(".checkpoint.")]  # what the kill left
    if what == "swap":
        assert not (run / "checkpoint").exists()  # the last good checkpoint is the one set aside
    else:
        assert json.loads((run / "checkpoint" / "config.json").read_text())["iteration"] == 3
    _resume_and_compare(straight, run, args, 3)


@pytest.mark.slow
def test_sigkill_from_outside_resumes_to_the_same_weights(procedural_store, il_checkpoint, straight, tmp_path):
    # The plain CLI, killed by another process once two iterations are logged: wherever that lands
    # (a rollout, an update, a validation, a checkpoint), the resumed run ends the same.
    run = tmp_path / "run"
    args = _args(procedural_store, il_checkpoint, run)
    proc = subprocess.Popen([sys.executable, "-m", "cli", *args], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, env=_env(), cwd=REPO)  # fmt: skip
    deadline = time.monotonic() + 120
    while proc.poll() is None and time.monotonic() < deadline and len(_rows(run / "iterations.csv")) < 2:
        time.sleep(0.005)
    os.kill(proc.pid, signal.SIGKILL)
    assert proc.wait(timeout=30) == -signal.SIGKILL, "the run ended before it was killed"
    last = next(p for p in (run / "checkpoint", run / ".checkpoint.old") if (p / "config.json").is_file())
    kept = int(json.loads((last / "config.json").read_text())["iteration"])
    assert 1 <= kept < ITERATIONS
    _resume_and_compare(straight, run, args, kept)
