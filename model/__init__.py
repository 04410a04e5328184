"""The EasyChauffeur planner: rectangle tokens, network, checkpoints, a checkpoint as a planner.

Imports only sim/."""
