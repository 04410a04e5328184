"""Pictures: scenarios, rollout frames and animations, the Ego-Shifting sweep figure, training curves."""
