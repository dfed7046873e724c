"""mftraj: map-free, behavior-driven trajectory prediction (MFTraj, Liao et al., IJCAI 2024).

Data flows one way: raw files -> ``tracks`` (canonical Parquet) -> ``features`` -> ``samples``
-> model. ``mftraj.pipeline`` owns everything up to the sample index; ``mftraj.model`` only reads
the shards the pipeline wrote.

The face for Python users (``docs/api.md``)::

    import mftraj
    mftraj.preprocess("ngsim", "raw", "out")           # the commands, with their defaults
    folder = mftraj.Folder("out")                      # splits, protocol, batches, features
    for batch in folder.batches("train", 32, shuffle=True): ...
    print(folder.score({"mine": my_predictor}).table())  # beside the baselines, as `mftraj evaluate`

``import mftraj`` loads none of this (nor torch): each name loads its module on first use.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from .version import __version__

if TYPE_CHECKING:
    from .api import evaluate, predict, preprocess, train
    from .config import (EvaluateConfig, ExecutionConfig, ModelConfig, PredictConfig, PreprocessConfig, TrainConfig,
                         UseConfig)
    from .model.data import Batch, Batches, Folder
    from .model.evaluate import Scores

_API = ("preprocess", "train", "evaluate", "predict")
_CONFIGS = ("PreprocessConfig", "ExecutionConfig", "ModelConfig", "TrainConfig", "UseConfig", "EvaluateConfig",
            "PredictConfig")
_DATA = ("Folder", "Batches", "Batch")
_EVALUATE = ("Scores",)

__all__ = ["__version__", *_API, *_DATA, *_EVALUATE, *_CONFIGS]


def __getattr__(name: str):
    # the module of a name is imported when the name is first read: a preprocessing script pays for
    # no torch, and `mftraj.Folder` for no Typer
    if name in _API:
        from . import api as module
    elif name in _CONFIGS:
        from . import config as module
    elif name in _DATA:
        from .model import data as module
    elif name in _EVALUATE:
        from .model import evaluate as module
    else:
        raise AttributeError(f"module 'mftraj' has no attribute {name!r}")
    value = getattr(module, name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
