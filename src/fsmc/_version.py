"""The package version (one place; `fsmc.__version__` and the tuner's fingerprints read it)."""

__version__ = "0.2.0"
