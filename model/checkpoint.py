"""Checkpoints: a directory that alone is enough to rebuild the planner.

    CKPT/config.json   format, preset, action space, token layout, what trained it
    CKPT/model.pt      the state dict (torch.save; loaded with weights_only=True)
    CKPT/trainer.pt    optimiser, step, epoch and RNG states (for --resume; weights_only too)

A checkpoint is written into a temporary sibling directory and renamed into place, so a reader
never sees a half-written one. `LearnedPlanner` plugs a checkpoint into the evaluator.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path

import torch

from model.network import ACTION_SPACES, EasyChauffeur
from model.tokens import LAYOUT_VERSION, TokenLayout, observe
from pipeline.errors import InputError

FORMAT = "ecd-checkpoint"
VERSION = 1
SIM_DYNAMICS = {"bicycle": "bicycle", "waypoints": "delta"}


def save_checkpoint(path: Path, model: EasyChauffeur, layout: TokenLayout, info: dict, trainer: dict | None = None):
    """Write CKPT atomically (temporary directory, then rename over any old one)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", dir=path.parent))
    try:
        config = {
            "format": FORMAT, "version": VERSION, "preset": model.preset, "action_space": model.action_space,
            "dynamics": SIM_DYNAMICS[model.action_space], "layout": layout.to_dict(), **info,
        }  # fmt: skip
        torch.save({k: v.detach().cpu() for k, v in model.state_dict().items()}, tmp / "model.pt")
        if trainer is not None:
            torch.save(trainer, tmp / "trainer.pt")
        (tmp / "config.json").write_text(json.dumps(config, indent=2, sort_keys=True))
        old = None
        if path.exists():
            old = path.with_name(f".{path.name}.old")
            shutil.rmtree(old, ignore_errors=True)
            os.replace(path, old)
        os.replace(tmp, path)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return path


def is_checkpoint(path: str | Path) -> bool:
    return (Path(path) / "config.json").is_file() and (Path(path) / "model.pt").is_file()


def read_config(path: Path) -> dict:
    path = Path(path)
    cfg_path = path / "config.json"
    if not cfg_path.is_file() or not (path / "model.pt").is_file():
        raise InputError(f"{path}: not a checkpoint (needs config.json and model.pt)")
    try:
        config = json.loads(cfg_path.read_text())
    except ValueError as exc:
        raise InputError(f"{cfg_path}: corrupt checkpoint config ({exc})") from None
    if config.get("format") != FORMAT:
        raise InputError(f"{cfg_path}: not an ecd checkpoint (format {config.get('format')!r})")
    if config.get("action_space") not in ACTION_SPACES:
        raise InputError(f"{cfg_path}: unknown action space {config.get('action_space')!r}")
    return config


def load_model(path: Path, device: str | torch.device = "cpu") -> tuple[EasyChauffeur, TokenLayout, dict]:
    config = read_config(path)
    model = EasyChauffeur(config["preset"], config["action_space"])
    try:
        state = torch.load(Path(path) / "model.pt", map_location="cpu", weights_only=True)
        model.load_state_dict(state)
    except Exception as exc:  # a truncated file, foreign pickles, mismatched tensors
        raise InputError(
            f"{path}/model.pt: corrupt or incompatible checkpoint weights ({str(exc).splitlines()[0]})"
        ) from None
    try:
        layout = TokenLayout(**config["layout"])
    except TypeError as exc:
        raise InputError(f"{path}/config.json: unknown token layout ({exc})") from None
    if layout.version != LAYOUT_VERSION:
        raise InputError(f"{path}: token layout version {layout.version}, this ecd reads version {LAYOUT_VERSION}")
    return model.to(device).eval(), layout, config


def load_trainer(path: Path) -> dict:
    file = Path(path) / "trainer.pt"
    if not file.is_file():
        raise InputError(f"{path}: no trainer state to resume from")
    try:
        return torch.load(file, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise InputError(f"{file}: corrupt trainer state ({str(exc).splitlines()[0]})") from None


class LearnedPlanner:
    """A trained network as a planner: tokenise the state, run the IL head."""

    def __init__(self, model: EasyChauffeur, layout: TokenLayout, name: str) -> None:
        self.model, self.layout, self.name = model, layout, name
        self.dynamics = SIM_DYNAMICS[model.action_space]

    @classmethod
    def load(cls, path: Path, dynamics: str | None = None, device: str | torch.device = "cpu") -> LearnedPlanner:
        model, layout, config = load_model(Path(path), device)
        path = Path(path)
        run = path.parent.name if path.name == "checkpoint" else path.name  # RUN/checkpoint -> RUN
        planner = cls(model, layout, f"{config.get('policy', 'il')}-{config['action_space']}:{run}")
        if dynamics is not None and dynamics != planner.dynamics:
            raise InputError(
                f"{path}: checkpoint acts in {config['action_space']} ({planner.dynamics} dynamics), "
                f"not {dynamics}; leave --dynamics out"
            )
        return planner

    @torch.no_grad()
    def act(self, sim, state) -> torch.Tensor:
        from model.network import compact

        device = state.yaw.device
        if next(self.model.parameters()).device != device:
            self.model.to(device)
        was_training = self.model.training
        self.model.eval()
        tok = observe(sim, state, self.layout)
        values, mask = compact(tok.values, tok.mask, self.layout)
        action = self.model(values, mask).to(state.yaw.dtype)
        self.model.train(was_training)
        return action
