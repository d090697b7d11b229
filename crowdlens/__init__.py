"""crowdlens: risk-sensitive robot crowd navigation with offline RL (simulator, datasets, models, evaluation)."""

__version__ = "0.1.0"
