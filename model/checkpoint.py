"""Checkpoints: a directory that alone is enough to rebuild the planner.

    CKPT/config.json   format, preset, action space, token layout, what trained it
    CKPT/model.pt      the state dict (torch.save; loaded with weights_only=True)
    CKPT/trainer.pt    optimiser, step, epoch and RNG states (for --resume; weights_only too)

A checkpoint is written into a temporary sibling directory (`.CKPT.*`) and renamed into place, so
a reader never sees a half-written one; a writer killed part-way leaves that sibling behind and,
killed between its two renames, the previous checkpoint set aside as `.CKPT.old` with no CKPT:
`recover_checkpoint` (the trainers' --resume) puts it back and clears the rest. `model/planner.py`
plugs a checkpoint into the evaluator.

Checkpoints written before the `Dynamics` vocabulary name the action space "waypoints"; they are
read as `delta` (the same action space).
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path

import torch

from model.network import EasyChauffeur
from model.tokens import LAYOUT_VERSION, TokenLayout
from sim.choices import Dynamics
from sim.errors import UserError

FORMAT = "ecd-checkpoint"
VERSION = 1


def save_checkpoint(path: Path, model: EasyChauffeur, layout: TokenLayout, info: dict, trainer: dict | None = None):
    """Write CKPT atomically (temporary directory, then rename over any old one)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", dir=path.parent))
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o777 & ~umask)  # mkdtemp makes it 0700; a checkpoint is an ordinary folder
    try:
        config = {
            "format": FORMAT, "version": VERSION, "preset": model.preset, "dropout": model.dropout,
            "dynamics": model.dynamics.value, "beta_offset": model.beta_offset, "head": model.head,
            "beta_param": model.beta_param,
            "layout": layout.to_dict(), **info,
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


def recover_checkpoint(path: Path) -> bool:
    """Undo what a `save_checkpoint` killed part-way left beside CKPT (only for the folder's one
    writer, the run holding its lock): with CKPT gone, the previous checkpoint set aside as
    `.CKPT.old` goes back into place; every other `.CKPT.*` (temporary directories, an old one
    not yet removed) is deleted. Returns whether a checkpoint was put back."""
    path = Path(path)
    if not path.parent.is_dir():
        return False
    old = path.with_name(f".{path.name}.old")
    restored = False
    if not path.exists() and is_checkpoint(old):
        os.replace(old, path)
        restored = True
    for p in path.parent.iterdir():
        if p.name.startswith(f".{path.name}.") and p.is_dir():
            shutil.rmtree(p, ignore_errors=True)
    return restored


def is_checkpoint(path: str | Path) -> bool:
    return (Path(path) / "config.json").is_file() and (Path(path) / "model.pt").is_file()


def read_config(path: Path) -> dict:
    path = Path(path)
    cfg_path = path / "config.json"
    if not cfg_path.is_file() or not (path / "model.pt").is_file():
        raise UserError(f"{path}: not a checkpoint (needs config.json and model.pt)")
    try:
        config = json.loads(cfg_path.read_text())
    except ValueError as exc:
        raise UserError(f"{cfg_path}: corrupt checkpoint config ({exc})") from None
    if config.get("format") != FORMAT:
        raise UserError(f"{cfg_path}: not an ecd checkpoint (format {config.get('format')!r})")
    if "action_space" in config:  # format 1 before `dynamics`
        raise UserError(f"{cfg_path}: a checkpoint of an older ecd (it records an action_space); run "
                        f"`ecd migrate {path}` first")  # fmt: skip
    try:
        config["dynamics"] = Dynamics(config.get("dynamics"))
    except ValueError:
        raise UserError(f"{cfg_path}: unknown dynamics {config.get('dynamics')!r}") from None
    return config


def load_layout(layout: dict, source: Path | str) -> TokenLayout:
    """The token layout recorded in a checkpoint or a token manifest, checked against this ecd."""
    try:
        out = TokenLayout(**layout)
    except TypeError as exc:
        raise UserError(f"{source}: unknown token layout ({exc})") from None
    if out.version != LAYOUT_VERSION:
        raise UserError(f"{source}: token layout version {out.version}, this ecd reads version {LAYOUT_VERSION}")
    return out


def load_model(path: Path, device: str | torch.device = "cpu") -> tuple[EasyChauffeur, TokenLayout, dict]:
    config = read_config(path)
    model = EasyChauffeur(config["preset"], config["dynamics"], config.get("dropout"), config.get("beta_offset", 1.0),
                          config.get("head", "il"), config.get("beta_param", "alpha-beta"))  # fmt: skip
    try:
        state = torch.load(Path(path) / "model.pt", map_location="cpu", weights_only=True)
        model.load_state_dict(state)
    except Exception as exc:  # a truncated file, foreign pickles, mismatched tensors
        raise UserError(
            f"{path}/model.pt: corrupt or incompatible checkpoint weights ({str(exc).splitlines()[0]})"
        ) from None
    layout = load_layout(config["layout"], Path(path) / "config.json")
    return model.to(device).eval(), layout, config


def load_trainer(path: Path) -> dict:
    file = Path(path) / "trainer.pt"
    if not file.is_file():
        raise UserError(f"{path}: no trainer state to resume from")
    try:
        return torch.load(file, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise UserError(f"{file}: corrupt trainer state ({str(exc).splitlines()[0]})") from None
