"""What the two trainers are made of: their configurations (il_config, ppo_config: torch-free, so the
CLI shows their defaults) and PPO's parts."""
