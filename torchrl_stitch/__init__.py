"""torchrl-stitch: keep a frozen driving policy working when its perception model changes."""

__version__ = "0.1.0"
