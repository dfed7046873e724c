"""``mftraj train``: a plain PyTorch loop over the cached shards, with checkpoints, resume and DDP.

Seed, build, loop over epochs, validate, checkpoint: nothing hidden. The batches and their order
(shuffle, bucketing, a rank's share) are :mod:`mftraj.model.data`'s, as a user's own model gets
them. The run folder ``OUT_DIR/runs/NAME/`` holds ``config.json`` (model, training and data configuration, and the
manifest key of the data it was trained on), ``metrics.jsonl`` (one JSON line per epoch: train
loss, learning rate, throughput, validation metrics, and ``best_criterion``), ``last.pt`` and
``best.pt`` (the lowest validation minFDE of the most probable mode, or the last epoch without a
validation split, recorded by name as ``best["criterion"]``; old checkpoints are read as what they
were, :func:`mftraj.model.metrics.best_criterion`). Every file is written atomically. ``resume`` continues from ``last.pt`` to the same
weights an uninterrupted run reaches: the shuffle of epoch e is seeded by (seed, e) and the torch
RNG state is saved with the weights.

Under ``torchrun --nproc-per-node N`` (the ``RANK``/``WORLD_SIZE`` variables) the model is wrapped
in DistributedDataParallel (gloo on CPU, NCCL on GPU), each rank takes every N-th sample of the
epoch's shuffle, and only rank 0 validates and writes. On a GPU the forward runs under automatic
mixed precision (bfloat16).
"""

from __future__ import annotations

import dataclasses
import io
import json
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from ..config import CHECKPOINTS, ConfigError, ModelConfig, TrainConfig, check_choice, from_dict, to_dict
from ..pipeline.schema import InputError
from ..pipeline.stages import store
from ..pipeline.stages.manifest import variant_key
from .data import Batches, Folder
from .device import resolve_device, rng_state, set_rng_state
from .baselines import own_history
from .evaluate import fit_linear, score
from .metrics import BEST_CRITERION, LAST_EPOCH, LEADERBOARD_K, OLD_BEST_OF_K, best_criterion
from .model import HistoryMLP, MFTraj, _last_observed, _masked_smooth_l1, param_counts
from .reader import ShardReader


def lr_at(cfg: TrainConfig, epoch: int, progress: float = 0.0) -> float:
    """Learning rate of epoch ``epoch`` (0-based); ``cosine``: at ``progress`` in [0, 1] of the run."""
    if cfg.schedule == "cosine":
        return cfg.lr_final + (cfg.lr - cfg.lr_final) * 0.5 * (1 + math.cos(math.pi * min(progress, 1.0)))
    if cfg.schedule == "step" and epoch >= math.ceil(cfg.lr_drop_at * cfg.epochs):
        return cfg.lr_final
    return cfg.lr


def adam(model: torch.nn.Module, lr: float, weight_decay: float = 0.0) -> torch.optim.Adam:
    """The trainer's optimizer: Adam, fused where this torch has the fused kernel for the device (the
    CPU's since torch 2.4): one pass over all parameters instead of a loop of small operations per
    tensor, ~3x faster a step on the default model; the same update to float rounding."""
    params = list(model.parameters())
    try:
        return torch.optim.Adam(params, lr=lr, weight_decay=weight_decay, fused=True)
    except RuntimeError:  # no fused kernel for this device in this torch
        return torch.optim.Adam(params, lr=lr, weight_decay=weight_decay)


def to_torch(batch: dict, device: torch.device) -> dict:
    """A batch (the reader's numpy arrays or :mod:`mftraj.model.data`'s tensors) as tensors on ``device``
    (int/bool kept, floats float32: the model's dtype)."""
    out = {}
    for k, v in batch.items():
        t = v if isinstance(v, torch.Tensor) else torch.from_numpy(np.ascontiguousarray(v))
        out[k] = (t.float() if t.is_floating_point() else t).to(device, non_blocking=True)
    return out


MIRRORED = ("hist", "disp", "rel", "fut")  # the batch entries holding local (x, y) positions


def mirror_batch(batch: dict, flip: torch.Tensor) -> dict:
    """Reflect the samples where ``flip`` [B] is true across the local x axis (y -> -y).

    A reflection keeps every distance, so the behavior features (centralities of distance
    graphs and their derivatives) are unchanged; only the positions flip.
    """
    sign = torch.where(flip, -1.0, 1.0).to(batch["fut"].dtype)
    out = dict(batch)
    for k in MIRRORED:
        v = batch[k].clone()
        shape = (-1,) + (1,) * (v.dim() - 2)
        v[..., 1] *= sign.view(shape)
        out[k] = v
    return out


AGENT_AXIS = ("hist", "disp", "rel", "feat", "mask", "agent_mask")  # batch entries with the [B, A] axes


def hide_inputs(batch: dict, hide: tuple[str, ...]) -> dict:
    """A numpy batch with the neighbours removed and/or the behavior features set to their mean (0).

    For diagnosis: how much a trained model relies on each input (``mftraj evaluate --hide``).
    """
    out = dict(batch)
    if "neighbours" in hide:
        out["agent_mask"] = batch["agent_mask"].copy()
        out["agent_mask"][:, 1:] = False
        out["mask"] = batch["mask"].copy()
        out["mask"][:, 1:] = False
    if "features" in hide:
        out["feat"] = np.zeros_like(batch["feat"])
    return out


PREDICT_CHUNK = 32  # samples per forward in model_predictor: the training batch, whose padding is bucketed too


def model_predictor(model: MFTraj, device: torch.device, amp: bool = False, hide: tuple[str, ...] = (),
                    probabilities: bool = False, chunk: int = PREDICT_CHUNK):
    """``batch -> [B, K, F, 2]`` numpy, in eval mode, for :func:`mftraj.model.evaluate.score`;
    with ``probabilities``, ``batch -> (pred [B, K, F, 2], prob [B, K])`` (prob 1 for K = 1).

    The batch is run in forwards of ``chunk`` samples of similar agent counts, each cut to its own
    widest sample, and put back in the batch's order. A batch in index order pads every sample to
    its widest one; the model computes on present agents and real edges only, but the padded
    inputs and the Linformer's [B, A, D] still grow with the widest sample. Absent slots change no
    sum (the model leaves them out and the Linformer pads to max_agents), so the trimming changes
    no prediction.
    """

    @torch.inference_mode()
    def predict(batch: dict):
        model.eval()
        batch = hide_inputs(batch, hide) if hide else batch
        arrays = {k: v for k, v in batch.items() if isinstance(v, np.ndarray)}
        width = arrays["agent_mask"].sum(1)  # present slots come first: slot 0, then the neighbours
        order = np.argsort(width, kind="stable")
        preds, probs = [], []
        for i in range(0, len(order), chunk):
            part = order[i : i + chunk]
            a = max(1, int(width[part].max()))
            sub = {k: (v[part, :a] if v.ndim >= 2 and k in AGENT_AXIS else v[part]) for k, v in arrays.items()}
            with torch.autocast(device.type, dtype=torch.bfloat16, enabled=amp):
                out = model(to_torch(sub, device), losses=False)
            preds.append(out["pred"].float().cpu().numpy())
            probs.append(out["prob"].float().cpu().numpy())
        back = np.argsort(order, kind="stable")
        pred, prob = np.concatenate(preds)[back], np.concatenate(probs)[back]
        return (pred, prob) if probabilities else pred

    # mode 0 of a K > 1 model trained with an anchor term is its K = 1 guess (single guess "anchor");
    # the predictions keep the network's mode order, so evaluate can find it
    predict.anchor_mode = model.cfg.n_modes > 1 and model.cfg.anchor_weight > 0
    return predict


def _save(path: Path, obj: dict) -> None:
    buf = io.BytesIO()
    torch.save(obj, buf)
    store.atomic_write_bytes(path, buf.getvalue())


def load_run(out_dir: Path, run: str, which: str = "best", device: str | torch.device = "cpu") -> tuple[MFTraj, dict]:
    """The model of a run (``best`` or ``last`` checkpoint) rebuilt from the checkpoint alone."""
    path = Path(out_dir) / "runs" / run / f"{check_choice(which, CHECKPOINTS, '--checkpoint')}.pt"
    if not path.exists():
        raise InputError(f"{path}: no such checkpoint (runs: {', '.join(list_runs(out_dir)) or 'none'})")
    return load_checkpoint(path, device)


def load_checkpoint(path: Path, device: str | torch.device = "cpu") -> tuple[MFTraj, dict]:
    """The model of a checkpoint file, rebuilt from the file alone, and the file's record."""
    ck = torch.load(path, map_location=device, weights_only=False)
    model = MFTraj(from_dict(ModelConfig, ck["model_config"]))
    if model.score is not None and not any(k.startswith("score.") for k in ck["model"]):
        raise InputError(f"{path}: a {model.cfg.n_modes}-mode checkpoint from before the score head; "
                         "retrain it (mftraj train --modes)")
    model.load_state_dict(ck["model"])
    if "best" in ck:  # by name, old checkpoints as what they were (chosen by the best of K before f322f22)
        ck["best"] = {**ck["best"], "criterion": best_criterion(ck)}
    return model.to(device), ck


def list_runs(out_dir: Path) -> list[str]:
    runs = Path(out_dir) / "runs"
    return sorted(p.name for p in runs.iterdir() if (p / "config.json").exists()) if runs.exists() else []


def data_key(reader: ShardReader) -> str:
    """The cache keys of the shards a run trains on: a run never resumes on other data."""
    return variant_key(reader.manifest)


def fitted_model_config(model_cfg: ModelConfig | None, reader: ShardReader) -> ModelConfig:
    """``model_cfg`` with the window lengths of the folder it trains on (what a checkpoint records)."""
    return dataclasses.replace(model_cfg or ModelConfig(), future_steps=reader.protocol.future,
                               history_steps=reader.protocol.history)


def run_record(reader: ShardReader, model_cfg: ModelConfig, cfg: TrainConfig, world: int = 1) -> dict:
    """What a run's ``config.json`` and checkpoints record: its configs and everything about its data.

    ``model_cfg`` as :func:`fitted_model_config` returns it.
    """
    return {"model_config": to_dict(model_cfg), "train_config": to_dict(cfg), "data_key": data_key(reader),
            "dataset": reader.dataset, "protocol": dataclasses.asdict(reader.protocol), "world_size": world,
            # what `mftraj predict` needs to treat new raw scenes exactly like the training data
            "rate_hz": reader.rate_hz, "preprocess_config": reader.manifest.config,
            "feature_stats": reader.manifest.feature_stats}


def config_differences(old, new, path: str = "") -> list[str]:
    """``path: old -> new`` for every leaf where two JSON-like values differ."""
    if isinstance(old, dict) and isinstance(new, dict):
        return [d for k in sorted(old.keys() | new.keys(), key=str)
                for d in config_differences(old.get(k), new.get(k), f"{path}.{k}" if path else str(k))]
    return [] if old == new else [f"{path}: {old!r} -> {new!r}"]


def run_differences(ck: dict, record: dict, train: bool = True) -> str:
    """What differs between a run's checkpoint ``ck`` and the run ``record`` asked for now, in one
    line ('' when nothing does): the data (its cache keys and feature statistics; the preprocessing
    options named where they differ), the model configuration and, with ``train``, the training one.

    The one check of ``--resume`` (``train=False``: a resumed run may get more epochs) and of reusing
    a finished run (:func:`mftraj.flows.run.train_or_reuse`). Configs are compared as configs, so a
    field added since the checkpoint was written takes its default.
    """
    parts = []
    if ck.get("data_key") != record["data_key"] or ck.get("feature_stats") != record["feature_stats"]:
        options = config_differences(ck.get("preprocess_config") or {}, record["preprocess_config"] or {})
        parts.append("the data: " + ("; ".join(options[:3]) if options else "other preprocessed files or statistics"))
    sections = [("model", ModelConfig, "model_config")] + ([("training", TrainConfig, "train_config")] if train else [])
    for label, cls, key in sections:
        have, want = to_dict(from_dict(cls, ck[key])), to_dict(from_dict(cls, record[key]))
        if have != want:
            parts.append(f"the {label} options: " + "; ".join(config_differences(have, want)[:3]))
    return "; ".join(parts)


@dataclass(frozen=True)
class TrainResult:
    """What :func:`run_train` did."""

    run: str  # the run's name
    folder: Path  # OUT_DIR/runs/<run>
    epochs: list[dict]  # the lines of metrics.jsonl, one per epoch done (resumed runs: the earlier ones too)
    best: dict  # epoch and val_minFDE of best.pt


def run_train(out_dir: Path, model_cfg: ModelConfig | None = None, cfg: TrainConfig | None = None,
              run: str | None = None, resume: bool = False, device: str = "auto", progress: bool = True) -> TrainResult:
    """Train one model on ``OUT_DIR``'s training split, validating on its val split each epoch.

    The steps: join the process group (:func:`_join`), build the model, start or resume the run
    (:func:`_start`, :func:`_resume`), then per epoch train (:func:`_train_epoch`), validate on
    rank 0 (:func:`_validate`), checkpoint (:func:`_checkpoint`) and agree on stopping (:func:`_stop`).
    """
    cfg = cfg or TrainConfig()
    proc = _join(device)
    try:
        data = Folder(out_dir)
        reader = data.reader
        if data.splits["train"] == 0:
            raise InputError(f"{out_dir}: no training samples")
        model_cfg = fitted_model_config(model_cfg, reader)
        run = run or time.strftime("%Y%m%d-%H%M%S")
        folder = Path(out_dir) / "runs" / run
        record = run_record(reader, model_cfg, cfg, proc.world)
        torch.manual_seed(cfg.seed)
        model = MFTraj(model_cfg).to(proc.device)
        if cfg.linear_init and model.residual is not None and not resume:
            linear_init(model, reader, cfg.seed)
        elif model.history is not None and not resume:  # unfitted, but reading standardised inputs
            own = _own_history(reader, "train")[0]
            for h in (model.history, model.modes_history):
                if h is not None:
                    h.standardise(own)
        opt = adam(model, cfg.lr, cfg.weight_decay)
        if resume:
            start, history, best = _resume(folder, record, model, opt, proc.device)
        else:
            start, history, best = 0, [], {"epoch": -1, "val_minFDE": float("inf"),
                                           "criterion": BEST_CRITERION if len(reader.indices("val")) else LAST_EPOCH}
            _start(folder, record, proc.rank)
        ddp = model
        if proc.world > 1:
            from torch.nn.parallel import DistributedDataParallel

            ddp = DistributedDataParallel(model, device_ids=[proc.device.index] if proc.device.type == "cuda" else None)
        batches = data.batches("train", cfg.batch_size, shuffle=True, seed=cfg.seed, bucket=cfg.bucket,
                               rank=proc.rank, world=proc.world)
        val_idx = reader.indices("val")
        clock = _Clock(cfg.max_minutes)
        for epoch in range(start, cfg.epochs):
            batches.set_epoch(epoch)
            line = _train_epoch(ddp, model, opt, batches, cfg, epoch, proc, clock, progress)
            if proc.rank == 0:
                if len(val_idx):
                    line |= _validate(reader, val_idx, model, proc.device, model_cfg.n_modes)
                history.append(line)
                # finished: every epoch done, or the time budget spent (a reused run is not extended)
                best = _checkpoint(folder, record, model, opt, proc.device, epoch, history, best,
                                   has_val=bool(len(val_idx)), finished=epoch + 1 == cfg.epochs or clock.out())
            if _stop(proc, clock):
                break
    finally:
        if proc.world > 1:
            torch.distributed.destroy_process_group()
    return TrainResult(run, folder, history, best)


@dataclass(frozen=True)
class _Process:
    """This process's place in a run: rank, world size (1 without torchrun) and device."""

    rank: int
    world: int
    device: torch.device

    @property
    def amp(self) -> bool:  # bfloat16 autocast on a GPU
        return self.device.type == "cuda"


def _join(device: str) -> _Process:
    """Rank and world from ``torchrun``'s variables; with several, the rank's GPU and the process group."""
    rank, world = int(os.environ.get("RANK", "0")), int(os.environ.get("WORLD_SIZE", "1"))
    dev = resolve_device(device)
    if world > 1:
        import torch.distributed as dist

        if dev.type == "cuda":
            dev = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
            torch.cuda.set_device(dev)
        dist.init_process_group("nccl" if dev.type == "cuda" else "gloo")
    return _Process(rank, world, dev)


class _Clock:
    """The run's time budget (``max_minutes``, 0: none), counted from the start of training."""

    def __init__(self, max_minutes: float):
        self.max_minutes, self.t0 = max_minutes, time.time()

    def share(self) -> float:
        """The share of the budget spent (0 without one)."""
        return (time.time() - self.t0) / 60 / self.max_minutes if self.max_minutes else 0.0

    def out(self) -> bool:
        return bool(self.max_minutes) and self.share() > 1


def _start(folder: Path, record: dict, rank: int) -> None:
    """A new run: refuse to overwrite one, write its ``config.json`` (rank 0)."""
    if rank == 0:
        if (folder / "last.pt").exists():
            raise ConfigError(f"{folder}: run exists; pass --resume to continue it or choose another --run")
        store.atomic_write_json(folder / "config.json", record)


def _resume(folder: Path, record: dict, model: MFTraj, opt: torch.optim.Optimizer,
            dev: torch.device) -> tuple[int, list[dict], dict]:
    """Weights, optimiser and RNG state from ``last.pt``; the first epoch to run, the history and the best."""
    if not (folder / "last.pt").exists():
        raise ConfigError(f"{folder}: nothing to resume (no last.pt)")
    ck = torch.load(folder / "last.pt", map_location=dev, weights_only=False)
    # a resumed run may be given more epochs or another budget, never other data or another model
    differs = run_differences(ck, record, train=False)
    if differs:
        raise ConfigError(f"{folder}: the checkpoint was made with other data or model options ({differs})")
    if best_criterion(ck) == OLD_BEST_OF_K:  # its best.pt would be compared across two criteria
        raise ConfigError(f"{folder}: best.pt was chosen by {OLD_BEST_OF_K} (a run from before the most probable "
                          f"mode's {BEST_CRITERION}); resuming would mix the two criteria; train a new run")
    model.load_state_dict(ck["model"])
    opt.load_state_dict(ck["optimizer"])
    set_rng_state(ck["rng"], dev)
    return ck["epoch"] + 1, ck["history"], ck["best"]


def _train_epoch(ddp: torch.nn.Module, model: MFTraj, opt: torch.optim.Optimizer, batches: Batches, cfg: TrainConfig,
                 epoch: int, proc: _Process, clock: _Clock, progress: bool) -> dict:
    """One pass over this rank's batches of the epoch; its line of ``metrics.jsonl`` (before validation)."""
    for g in opt.param_groups:
        g["lr"] = lr_at(cfg, epoch)
    steps = len(batches)
    model.train()
    t0, total, n, wait = time.time(), 0.0, 0, 0.0
    it = iter(batches)
    bar = tqdm(range(steps), desc=f"epoch {epoch + 1}/{cfg.epochs}", disable=not progress or proc.rank != 0)
    for s in bar:
        if cfg.schedule == "cosine":  # the share of the epochs or of the time budget done, whichever is more
            done = max((epoch * steps + s) / (cfg.epochs * steps), clock.share())
            for g in opt.param_groups:
                g["lr"] = lr_at(cfg, epoch, done)
        tw = time.perf_counter()
        batch = to_torch(next(it), proc.device)
        if cfg.mirror:  # drawn from (seed, epoch, step): a resumed run flips the same samples
            flip = np.random.default_rng([cfg.seed, epoch, s, proc.rank]).random(len(batch["index"])) < 0.5
            batch = mirror_batch(batch, torch.from_numpy(flip).to(proc.device))
        wait += time.perf_counter() - tw
        with torch.autocast(proc.device.type, dtype=torch.bfloat16, enabled=proc.amp):
            out = ddp(batch)
        loss, _ = model.loss(batch, out)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        if cfg.grad_clip > 0:
            for group in model.clip_groups():
                torch.nn.utils.clip_grad_norm_(group, cfg.grad_clip)
        opt.step()
        total += float(loss.detach()) * len(batch["index"])
        n += len(batch["index"])
        bar.set_postfix(loss=f"{total / n:.3f}", samples_s=f"{n / (time.time() - t0):.0f}")
        # One process ends the epoch where the budget runs out (the cosine rate is at its floor
        # by then), so a slow machine does not run a whole epoch past it; under torchrun the
        # ranks would have to agree at every step, so they stop at the epoch's end instead.
        if proc.world == 1 and clock.out():
            break
    line = {"epoch": epoch + 1, "lr": opt.param_groups[0]["lr"], "train_loss": total / n,
            "samples_per_s": n * proc.world / (time.time() - t0), "data_wait_share": wait / (time.time() - t0)}
    if n < steps * cfg.batch_size:  # n and steps are this rank's
        line["steps"] = n // cfg.batch_size  # cut by the time budget
    if proc.world > 1:
        line["ranks_agree"] = _ranks_agree(model)
    return line


def _validate(reader: ShardReader, val_idx: np.ndarray, model: MFTraj, dev: torch.device, n_modes: int) -> dict:
    """The validation split's metrics of ``model``, as ``val_*`` keys of the epoch's line."""
    v = score(reader, val_idx, {"model": model_predictor(model, dev, dev.type == "cuda", probabilities=True)})["model"]
    line = {f"val_{k}": v[k] for k in ("minADE", "minFDE", "MR")} | {"val_rmse": v["rmse"]}
    if n_modes > 1:  # the leaderboard's view; at K = 1 it repeats the keys above
        kk = min(LEADERBOARD_K, n_modes)  # named by the K scored: a best of three is _k3, not _k6
        line |= {f"val_{k}": v[k] for k in ("minFDE_k1", f"minFDE_k{kk}", f"MR_k{kk}", f"brier_minFDE_k{kk}")}
    return line


def _checkpoint(folder: Path, record: dict, model: MFTraj, opt: torch.optim.Optimizer, dev: torch.device, epoch: int,
                history: list[dict], best: dict, has_val: bool, finished: bool) -> dict:
    """Write ``last.pt`` (and ``best.pt`` when this epoch's val minFDE is the best) and ``metrics.jsonl``; the best."""
    line = history[-1]
    state = {**record, "model": model.state_dict(), "optimizer": opt.state_dict(), "epoch": epoch,
             "rng": rng_state(dev), "history": history, "best": best, "finished": finished}
    criterion = BEST_CRITERION if has_val else LAST_EPOCH
    line["best_criterion"] = criterion  # by name, in metrics.jsonl as in the checkpoint
    if line.get("val_minFDE", -epoch) <= best["val_minFDE"] or not has_val:
        best = {"epoch": epoch + 1, "val_minFDE": line.get("val_minFDE", float("nan")), "criterion": criterion}
        state["best"] = best
        _save(folder / "best.pt", state)
    # the checkpoint first: a run killed between the two writes resumes from last.pt, whose
    # history rewrites the log at the next epoch
    _save(folder / "last.pt", state)
    store.atomic_write_bytes(folder / "metrics.jsonl", "".join(json.dumps(h) + "\n" for h in history).encode())
    return best


def _stop(proc: _Process, clock: _Clock) -> bool:
    """Whether the time budget is spent, as rank 0's clock says (every rank leaves at the same epoch)."""
    if proc.world == 1:
        return clock.out()
    torch.distributed.barrier()
    flag = torch.tensor([float(clock.out())], device=proc.device)
    torch.distributed.broadcast(flag, 0)
    return bool(flag.item())


def linear_init(model: MFTraj, reader: ShardReader, seed: int = 0) -> None:
    """Set the linear residual to the ridge fit of the training split (the linear baseline's weights),
    and a history MLP (``history_mlp``) to its fit of the ridge fit's residuals (:func:`fit_history`).

    Both map the same inputs (the target's history positions and mask) to the future, so the model
    starts at the fit and its network only has the scene's correction to learn.
    """
    lin = fit_linear(reader)
    w = lin.w  # [F, 3H + 1, 2]: history positions and mask, then the constant
    weight = w[:, :-1].transpose(0, 2, 1).reshape(-1, w.shape[1] - 1)  # row (f, xy)
    for residual in (model.residual, model.modes_residual):  # every mode's (dedicated anchor: two layers)
        if residual is None:
            continue
        k = residual.out_features // weight.shape[0]
        with torch.no_grad():
            residual.weight.copy_(torch.from_numpy(np.tile(weight, (k, 1))))  # row (k, f, xy)
            residual.bias.copy_(torch.from_numpy(np.tile(w[:, -1].reshape(-1), k)))
    if model.history is None:
        return
    fitted = fit_history(reader, lin, model.cfg.history_mlp, seed)
    for history in (model.history, model.modes_history):
        if history is None:
            continue
        state = {k: v.clone() for k, v in fitted.state_dict().items()}
        last = f"net.{len(history.net) - 1}"
        k = history.net[-1].out_features // fitted.net[-1].out_features
        state[f"{last}.weight"], state[f"{last}.bias"] = state[f"{last}.weight"].repeat(k, 1), state[f"{last}.bias"].repeat(k)
        history.load_state_dict(state)


HISTORY_FIT = {"epochs": 60, "batch_size": 64, "lr": 1e-3, "weight_decay": 1e-4}  # measured in docs/samples.md


def fit_history(reader: ShardReader, lin, hidden: int, seed: int = 0) -> HistoryMLP:
    """A one-mode :class:`HistoryMLP` fit on the training split to what the ridge fit ``lin`` leaves
    (the model's own smooth-L1 on the future), the epoch kept the one of the lowest validation
    minFDE, the zero start (the ridge fit alone) included (the last epoch without a validation split).

    Its initial weights and shuffles draw from generators of their own, seeded by ``seed``, so the
    global one (the network's later draws) is where it was; on CPU it takes seconds (3,700
    Argoverse 1 samples: ~15 s).
    """
    tr = _own_history(reader, "train", lin)
    va = _own_history(reader, "val", lin) if len(reader.indices("val")) else None
    with torch.random.fork_rng(devices=[]):  # its initial weights too: the global generator stays where it was
        torch.manual_seed(seed)
        net = HistoryMLP(tr[0].shape[1], hidden, 1, tr[1].shape[1])
    net.standardise(tr[0])
    opt = torch.optim.Adam(net.parameters(), HISTORY_FIT["lr"], weight_decay=HISTORY_FIT["weight_decay"])
    gen = torch.Generator().manual_seed(seed)
    steps = tr[1].shape[1]

    def fde(d):
        with torch.no_grad():
            pred = d[3] + net(d[0]).view(-1, steps, 2)
        last = _last_observed(d[2].bool())
        err = (pred - d[1])[torch.arange(len(pred)), last].norm(dim=-1)
        seen = d[2].bool().any(-1)
        return float(err[seen].mean()) if seen.any() else float("inf")

    # the zero start (the ridge fit alone) competes too: the fit is never worse than it on validation
    best, keep = (fde(va), {k: t.clone() for k, t in net.state_dict().items()}) if va is not None else (0.0, None)
    for _ in range(HISTORY_FIT["epochs"]):
        perm = torch.randperm(len(tr[0]), generator=gen)
        for i in range(0, len(perm), HISTORY_FIT["batch_size"]):
            j = perm[i:i + HISTORY_FIT["batch_size"]]
            loss = _masked_smooth_l1(tr[3][j] + net(tr[0][j]).view(-1, steps, 2), tr[1][j], tr[2][j].bool())
            opt.zero_grad()
            loss.backward()
            opt.step()
        if va is not None and (v := fde(va)) < best:
            best, keep = v, {k: t.clone() for k, t in net.state_dict().items()}
    if keep is not None:
        net.load_state_dict(keep)
    return net


def _own_history(reader: ShardReader, split: str, lin=None) -> list[torch.Tensor]:
    """The split's target histories as the model's linear paths read them ([N, 3H]: positions, 0
    where hidden, then the mask), futures [N, F, 2] (0 where unobserved), future masks [N, F] and,
    given the ridge fit ``lin``, its predictions [N, F, 2]."""
    own, fut, fm, base = [], [], [], []
    for b in reader.batches(reader.indices(split), 512):
        own.append(own_history(b))
        fut.append(np.nan_to_num(b["fut"]))
        fm.append(b["fut_mask"])
        if lin is not None:
            base.append(lin.predict(b)[:, 0])
    return [torch.from_numpy(np.concatenate(v)).float() for v in (own, fut, fm, base) if v]


def _ranks_agree(model: torch.nn.Module) -> bool:
    """True if every rank holds bit-identical weights (DDP keeps them in sync)."""
    import torch.distributed as dist

    flat = torch.cat([p.detach().float().reshape(-1).cpu() for p in model.parameters()])
    mine = torch.tensor([float(flat.double().sum()), float((flat.double() ** 2).sum())])
    every = [torch.zeros_like(mine) for _ in range(dist.get_world_size())]
    dist.all_gather(every, mine)
    return all(torch.equal(every[0], e) for e in every)


def describe_model(model_cfg: ModelConfig) -> str:
    """Parameter count per module and a last line ``total parameters: N``."""
    counts = param_counts(MFTraj(model_cfg))
    lines = [f"{k:<12} {v:>10,}" for k, v in counts.items() if k != "total"]
    return "\n".join(lines + [f"total parameters: {counts['total']}"])
