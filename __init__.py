"""mftraj: map-free, behavior-driven trajectory prediction (MFTraj, Liao et al., IJCAI 2024).

Data flows one way: raw files -> ``tracks`` (canonical Parquet) -> ``features`` -> ``samples``
-> model. ``mftraj.pipeline`` owns everything up to the sample index; ``mftraj.model`` only reads
the shards the pipeline wrote.
"""

__version__ = "0.1.0"
