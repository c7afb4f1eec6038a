"""powerkit: offline model-based RL by POWER (Policy Optimization with World-model Ensemble Rollouts)."""

__version__ = "0.1.0"
