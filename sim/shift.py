"""Ego-Shifting (paper §3.3, SPEC §2): perturb the SDC's initial pose for robustness evaluation.

Before the first controlled step the SDC's current state is moved by (Δx, Δy) in its own frame
and turned by Δyaw; the velocity keeps its magnitude and turns with the yaw. Each component is
σ·z clipped to ±max with z ~ N(0, 1) and σ = sigma_fraction·max (ecd's choice, default 0.5: the
paper only says "Gaussian"). A draw is valid when the shifted box overlaps no other valid object
and is not offroad; invalid draws are redrawn, up to max_retries draws in all, after which the
unshifted state is kept.

Determinism: z comes from a counter-based hash (SplitMix64) keyed by (scenario id, seed, mode),
so a scenario gets the same shifts whatever the batch, device or planner. The key leaves out the
magnitudes on purpose: a sweep uses common random numbers, so larger settings scale the same
draws (up to clipping and validity).
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass

import numpy as np
import torch

from sim.choices import ShiftMode
from sim.errors import UserError

MAX_SENSIBLE_XY = 20.0  # m: beyond this a "shift" is a different scenario
MAX_SENSIBLE_YAW = math.pi / 2  # rad


@dataclass(frozen=True)
class ShiftConfig:
    """One Ego-Shifting setting. max_yaw is in radians (the CLI takes degrees)."""

    mode: ShiftMode = ShiftMode.NONE
    max_xy: float = 0.0  # m
    max_yaw: float = 0.0  # rad
    seed: int = 0
    sigma_fraction: float = 0.5
    max_retries: int = 10

    def __post_init__(self) -> None:
        object.__setattr__(self, "mode", ShiftMode.parse(self.mode))
        if not 0.0 <= self.max_xy <= MAX_SENSIBLE_XY:
            raise UserError(f"shift max xy {self.max_xy} m is outside [0, {MAX_SENSIBLE_XY:g}] m")
        if not 0.0 <= self.max_yaw <= MAX_SENSIBLE_YAW:
            raise UserError(f"shift max yaw {math.degrees(self.max_yaw):g} deg is outside [0, 90] deg")
        if self.max_retries < 1 or self.sigma_fraction <= 0:
            raise UserError("shift max_retries must be >= 1 and sigma_fraction > 0")

    @property
    def active(self) -> bool:
        xy = self.mode in ("axis", "both") and self.max_xy > 0
        yaw = self.mode in ("yaw", "both") and self.max_yaw > 0
        return xy or yaw

    @property
    def label(self) -> str:
        if not self.active:
            return "none"
        return f"{self.mode}:xy={self.max_xy:g}m,yaw={math.degrees(self.max_yaw):g}deg,seed={self.seed}"


_MASK64 = np.uint64(0xFFFFFFFFFFFFFFFF)


def _splitmix64(x: np.ndarray) -> np.ndarray:
    x = (x + np.uint64(0x9E3779B97F4A7C15)) & _MASK64
    x = ((x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)) & _MASK64
    x = ((x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)) & _MASK64
    return x ^ (x >> np.uint64(31))


def scenario_keys(scenario_ids: tuple[str, ...] | list[str], seed: int, mode: str) -> np.ndarray:
    """(B,) uint64 keys: a hash of (scenario id, seed, mode)."""
    digest = [hashlib.blake2b(f"{sid}\0{seed}\0{mode}".encode(), digest_size=8).digest() for sid in scenario_ids]
    return np.frombuffer(b"".join(digest), dtype="<u8").copy()


def standard_normals(keys: np.ndarray, draws: int) -> np.ndarray:
    """(B, draws, 3) float64 N(0, 1) numbers, a pure function of the keys (Box–Muller on SplitMix64)."""
    counter = np.arange(draws * 3 * 2, dtype=np.uint64)
    with np.errstate(over="ignore"):
        bits = _splitmix64(keys[:, None] ^ _splitmix64(counter)[None, :])
    u = ((bits >> np.uint64(11)).astype(np.float64) + 0.5) / float(1 << 53)  # (0, 1)
    u1, u2 = u[:, 0::2], u[:, 1::2]
    z = np.sqrt(-2.0 * np.log(u1)) * np.cos(2.0 * np.pi * u2)
    return z.reshape(len(keys), draws, 3)


def candidate_shifts(cfg: ShiftConfig, scenario_ids, device: torch.device | str = "cpu") -> torch.Tensor:
    """(B, max_retries, 3) candidate (Δx, Δy, Δyaw) per scenario, in draw order."""
    b = len(scenario_ids)
    if not cfg.active:
        return torch.zeros(b, 1, 3, dtype=torch.float32, device=device)
    z = standard_normals(scenario_keys(scenario_ids, cfg.seed, cfg.mode), cfg.max_retries)
    use_xy = cfg.mode in ("axis", "both")
    use_yaw = cfg.mode in ("yaw", "both")
    bound = np.array([cfg.max_xy * use_xy, cfg.max_xy * use_xy, cfg.max_yaw * use_yaw])
    shifts = np.clip(z * cfg.sigma_fraction * bound, -bound, bound)
    return torch.as_tensor(shifts, dtype=torch.float32, device=device)


def apply_shift(x, y, yaw, vx, vy, shift: torch.Tensor):
    """Shifted (x, y, yaw, vx, vy), each (...), for shift (..., 3) in the SDC's own frame."""
    dx, dy, dyaw = shift.unbind(-1)
    c, s = torch.cos(yaw), torch.sin(yaw)
    cr, sr = torch.cos(dyaw), torch.sin(dyaw)
    new_yaw = torch.remainder(yaw + dyaw + math.pi, 2 * math.pi) - math.pi
    return x + c * dx - s * dy, y + s * dx + c * dy, new_yaw, cr * vx - sr * vy, sr * vx + cr * vy
