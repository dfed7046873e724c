"""Compositions above both layers: chains of pipeline stages and model steps (``run``, ``demo``,
``predict`` on raw files, ``robustness``, ``ablate``, ``report``). ``cli.py`` calls these; neither
``pipeline/`` nor ``model/`` imports them."""
