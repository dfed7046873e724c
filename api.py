"""The commands as Python functions: what ``mftraj preprocess/train/evaluate/predict`` call, with their defaults.

Each takes the command's arguments and its typed config objects (``config.py``; a ``None`` config is
that command's defaults) and returns the library's result object. ``cli.py`` calls these very
functions, so a script and the command line compute the same thing. Nothing heavy loads until a
function runs: ``preprocess`` never imports torch.

    import mftraj
    mftraj.preprocess("ngsim", "raw", "out")
    mftraj.train("out", config=mftraj.TrainConfig(epochs=2), run="first")
    print(mftraj.evaluate("out", mftraj.EvaluateConfig(run="first")).folder)
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from .config import (
    BASELINES,
    EvaluateConfig,
    ExecutionConfig,
    ModelConfig,
    PredictConfig,
    PreprocessConfig,
    TrainConfig,
    UseConfig,
    parse_shard,
)

if TYPE_CHECKING:
    from .flows.predict import PredictResult
    from .model.evaluate import EvaluateResult
    from .model.train import TrainResult
    from .pipeline.stages.preprocess import PreprocessResult


def preprocess(dataset: str, raw_dir: Path | str, out_dir: Path | str, config: PreprocessConfig | None = None,
               execution: ExecutionConfig | None = None, *, progress: bool = True) -> PreprocessResult:
    """``mftraj preprocess``: raw files -> tracks -> imputed -> features -> samples in ``out_dir``
    (cached: a stage whose inputs and options did not change is not recomputed).

    ``config``: what the stages compute; ``execution``: how the work is spread (processes, chunks,
    shards, Ray). The result has ``manifest``, ``computed`` (chunks per stage), ``skipped`` scenes.
    """
    from .pipeline.stages.preprocess import run_preprocess

    ex = execution or ExecutionConfig()
    return run_preprocess(dataset, Path(raw_dir), Path(out_dir), config or PreprocessConfig(), workers=ex.workers,
                          shard=parse_shard(ex.shard), chunk_scenes=ex.chunk_scenes, progress=progress,
                          executor=ex.executor, address=ex.address)


def train(out_dir: Path | str, model: ModelConfig | None = None, config: TrainConfig | None = None, *,
          run: str | None = None, resume: bool = False, device: str = "auto", progress: bool = True) -> TrainResult:
    """``mftraj train``: train MFTraj on ``out_dir``'s training split into ``out_dir/runs/<run>``
    (default name: a timestamp). The result has ``run``, ``folder``, ``epochs`` and ``best``."""
    from .model.train import run_train

    UseConfig(device=device)  # the device option's checks, as the command's
    return run_train(Path(out_dir), model, config, run=run, resume=resume, device=device, progress=progress)


def evaluate(out_dir: Path | str, config: EvaluateConfig | None = None, use: UseConfig | None = None, *,
             progress: bool = True) -> EvaluateResult:
    """``mftraj evaluate``: score a run (``config.run``), a predictions file (``config.predictions``)
    or the baselines alone on a split, and write ``out_dir/eval/<name>/`` (metrics.json, metrics.md,
    horizon.png). The result has ``folder`` and ``metrics`` (what metrics.json holds).

    To score a model of your own without writing a report, use :meth:`mftraj.Folder.score`.
    """
    cfg, use, out_dir = config or EvaluateConfig(), use or UseConfig(), Path(out_dir)
    if cfg.run:
        from .flows.run import evaluate_run

        return evaluate_run(out_dir, cfg.run, use.checkpoint, split=use.split, hide=cfg.hide, name=cfg.name,
                            progress=progress, device=use.device, annotations=cfg.annotations,
                            probabilities=cfg.probabilities, single_guess=cfg.single_guess)
    if cfg.predictions:
        from .model.predictions import run_evaluate_predictions

        return run_evaluate_predictions(out_dir, cfg.predictions, split=use.split, name=cfg.name, progress=progress,
                                        annotations=cfg.annotations, probabilities=cfg.probabilities,
                                        single_guess=cfg.single_guess)
    from .model.annotations import open_reader
    from .model.evaluate import default_split, report_name, run_evaluate

    reader = open_reader(out_dir, cfg.annotations)
    split = use.split or default_split(reader)
    name = cfg.name or report_name(f"baseline-{cfg.baseline}" if cfg.baseline else "baselines", split,
                                   annotations=cfg.annotations, probabilities=cfg.probabilities,
                                   single_guess=cfg.single_guess)
    return run_evaluate(out_dir, None, split=split, name=name,
                        baselines=(cfg.baseline,) if cfg.baseline else BASELINES, progress=progress,
                        reader=reader, probabilities=cfg.probabilities, single_guess=cfg.single_guess)


def predict(checkpoint: Path | str, raw: Path | str, config: PredictConfig | None = None, *, device: str = "auto",
            progress: bool = True) -> PredictResult:
    """``mftraj predict``: a trained checkpoint on raw scenes (a file or a folder): the same parsing,
    imputation and features, then one row per target, mode and future step in ``config.output``
    (Parquet, docs/predictions.md). The result has ``path``, ``targets``, ``modes``, ``steps``, ``rows``."""
    from .flows.predict import run_predict

    cfg = config or PredictConfig()
    UseConfig(device=device)
    return run_predict(Path(checkpoint), Path(raw), cfg.output, dataset=cfg.dataset, work_dir=cfg.work_dir,
                       progress=progress, device=device, probabilities=cfg.probabilities, stride=cfg.stride)
