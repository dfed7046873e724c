"""The package version, in a module of its own: the stages record it, and importing it loads nothing else."""

__version__ = "0.1.0"
