"""TVF-DiT: a compact task-aligned imitation-learning policy for dual-arm laboratory robots."""

__version__ = "0.1.0"
