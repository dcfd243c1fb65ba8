"""CLI commands of the core package (one module per command)."""
