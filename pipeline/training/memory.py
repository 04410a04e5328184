"""How much memory PPO's environment slots need, checked before a run builds them: per slot its
simulator rows (the bank's bytes per scenario) and their state, its rollout buffer and the
encoder's activations, against what the device has free (CUDA's free memory, or the host's
MemAvailable). A --num-envs that cannot fit is refused with the largest that would.
"""

from __future__ import annotations

from pathlib import Path

import torch

from model.tokens import TokenLayout
from pipeline.training.ppo_config import PPOConfig
from pipeline.util.input_error import InputError
from sim.bank import ScenarioBank


def rollout_buffer_bytes(rollout_steps: int, tokens: int) -> int:
    """Bytes of one slot's rollout buffer: tokens, mask, actions, log-probs, values, rewards."""
    return rollout_steps * (tokens * 8 * 4 + 64)


def check_env_memory(bank: ScenarioBank, envs: int, cfg: PPOConfig, layout: TokenLayout, device) -> dict:
    """Bytes one slot needs (its simulator rows, its rollout buffer, activations) against what
    the device has free; refuses a --num-envs that cannot fit."""
    per_row = bank.bytes_per_scenario()
    tokens = layout.num_tokens
    buffer = rollout_buffer_bytes(cfg.rollout_steps, tokens)
    activations = tokens * 1024 * 4 * 6  # encoder activations of one observation (rollout forward)
    per_env = 2 * per_row + buffer + activations  # simulator rows, their state (about as large), buffer
    need = envs * per_env
    if device.type == "cuda":
        free = torch.cuda.mem_get_info(device)[0]
    else:
        free = None
        try:
            for line in Path("/proc/meminfo").read_text().splitlines():
                if line.startswith("MemAvailable:"):
                    free = int(line.split()[1]) * 1024
        except OSError:
            pass
    if free is not None and need > 0.9 * free:
        raise InputError(
            f"--num-envs {envs} needs about {need / 2**30:.1f} GiB ({per_env / 2**20:.2f} MiB per env) on "
            f"{device.type}, {free / 2**30:.1f} GiB is free; use at most {int(0.9 * free // per_env)} envs per process"
        )
    return {"bytes_per_env": int(per_env), "bytes_needed": int(need), "bytes_free": free}
