"""``mftraj info`` and ``mftraj report``: what a folder holds, and every result in it in one page.

``info`` reads only manifests, run records and metric files (no Parquet data), so it is instant
on any folder; it lists the folder's data variants (:mod:`mftraj.flows.variants`) when it holds
more than one. ``report`` collects the evaluations (``eval/*``), robustness tables
(``robustness/*``), the ablation tables (``ablation/*``) and the figures (``plots/*``) of a folder
and its missing-frame sets into ``OUT_DIR/report.md``, with relative links to the images.
"""

from __future__ import annotations

import json
import shlex
from pathlib import Path

from ..config import DATASET_REGISTRY, PreprocessConfig, from_dict
from ..model.metrics import best_criterion
from ..model.reader import describe
from ..pipeline.samples import describe_protocol
from ..pipeline.stages import store
from ..pipeline.stages.manifest import MANIFEST, read_manifest
from .variants import folder_variants


def _size(folder: Path) -> int:
    return sum(p.stat().st_size for p in folder.rglob("*") if p.is_file()) if folder.exists() else 0


def _mb(n: int) -> str:
    return f"{n / 1e6:,.1f} MB"


def _runs(folder: Path) -> list[dict]:
    out = []
    for cfg in sorted((folder / "runs").glob("*/config.json")):
        rec = json.loads(cfg.read_text())
        log = cfg.parent / "metrics.jsonl"
        lines = [json.loads(x) for x in log.read_text().splitlines()] if log.exists() else []
        best = min(lines, key=lambda h: h.get("val_minFDE", float("inf")), default=None)
        out.append({"run": cfg.parent.name, "ablation": rec["model_config"]["ablation"],
                    "modes": rec["model_config"].get("n_modes", 1),
                    "epochs_done": len(lines), "epochs": rec["train_config"]["epochs"],
                    "best_epoch": best["epoch"] if best else None,
                    # best.pt's criterion by name: old runs chose it by the best of K (model.metrics.best_criterion)
                    "best_criterion": (lines[-1].get("best_criterion") if lines else None)
                    or best_criterion({"model_config": rec["model_config"], "history": lines}),
                    **{f"val_{k}": best.get(f"val_{k}") if best else None
                       for k in ("minADE", "minFDE", "MR", "minFDE_k6", "brier_minFDE_k6")}})
    return out


def _evaluations(folder: Path) -> list[dict]:
    """Each evaluation's headline: the leaderboard's minFDE at K = 1 and 6 and brier-minFDE of its model
    (or of its baselines, for a baselines-only report)."""
    out = []
    for path in sorted((folder / "eval").glob("*/metrics.json")):
        m = json.loads(path.read_text())
        scored = {m.get("model", "model"): m} if "minFDE" in m else {
            k: v for k, v in m.items() if isinstance(v, dict) and "minFDE" in v and not k.startswith("baseline_")}
        if not scored:
            scored = {k: v for k, v in m.items() if isinstance(v, dict) and k.startswith("baseline_")}
        out.append({"name": path.parent.name, "split": m.get("split"),
                    "scores": {k: {n: v.get(n) for n in ("k", "minFDE_k1", "minFDE_k6", "brier_minFDE_k6", "n_scored")}
                               for k, v in scored.items()}})
    return out


def folder_info(out_dir: Path) -> dict:
    """Stages, options, sizes, samples per split, derived sets and runs of a preprocessed folder."""
    out_dir = Path(out_dir)
    m = read_manifest(out_dir)
    splits = describe(out_dir)
    info = {
        "folder": str(out_dir), "dataset": m.dataset, "rate_hz": m.rate_hz, "chunks": len(m.chunks),
        "rows": sum(c.rows for c in m.chunks), "samples": dict(sorted(splits.items())),
        "stages": {st: {"folder": d["folder"], "size": _size(out_dir / d["folder"])} for st, d in m.stages.items()},
        "config": m.config, "runs": _runs(out_dir), "missing": m.missing,
        "evaluations": _evaluations(out_dir), "variants": folder_variants(out_dir),
        "derived": [], "skipped": m.skipped or {}, "ignored_columns": m.ignored_columns or {},
        "protocol": describe_protocol(m.preprocess_config.samples, m.dataset, m.rate_hz),
    }
    for sub in sorted(out_dir.glob("missing-*/" + MANIFEST)):
        d = folder_info(sub.parent)
        info["derived"].append({k: d[k] for k in ("folder", "samples", "missing", "runs")}
                               | {"size": sum(s["size"] for s in d["stages"].values())})
    return info


def format_info(info: dict) -> str:
    """``folder_info`` as aligned text tables."""
    cfg = from_dict(PreprocessConfig, info["config"])
    f, s = cfg.features, cfg.samples
    lines = [f"{info['folder']}: {info['dataset']} at {info['rate_hz']:g} Hz, {info['chunks']} chunks, "
             f"{info['rows']:,} track rows"]
    if info.get("protocol"):
        lines.append(f"protocol: {info['protocol']}")
    if info["missing"]:
        mi = info["missing"]
        lines.append(f"missing-frame set: drop {mi['drop']} of {mi['history']} steps, {mi['pattern']}, seed {mi['seed']}")
    lines += ["", "stage      folder      size"]
    lines += [f"{st:<10} {d['folder']:<11} {_mb(d['size']):>10}" for st, d in info["stages"].items()]
    lines += ["", "options: " + f"graph radius {f.radius_m:g} m, weighting {f.weighting}, degree {f.degree}, "
              f"closeness {f.closeness}, eigenvector {f.eigenvector}, power {f.power}; "
              f"max gap {cfg.impute.max_gap_s:g} s; split {s.split or 'dataset default'}, neighbours "
              f"{s.neighbours or 'dataset default'}, train targets {s.train_targets}"
              + (f", heading from t-{s.heading_steps}" if DATASET_REGISTRY[info["dataset"]].scenario else ""),
              "samples: " + ", ".join(f"{k} {v:,}" for k, v in info["samples"].items())]
    if len(info.get("variants", [])) > 1 or any(not v["current"] for v in info.get("variants", [])):
        lines += ["", "data variants (options: the current one's -> the variant's; mftraj clean removes those no run uses)",
                  f"{'variant':<12} {'size':>10} {'only here':>10}   {'runs':<20} options"]
        for v in info["variants"]:
            lines.append(f"{v['key'][:10] + (' *' if v['current'] else ''):<12} {_mb(v['size']):>10} {_mb(v['own']):>10}   "
                         f"{', '.join(v['runs']) or '-':<20} {'; '.join(v['options']) or 'current'}")
    if info.get("skipped"):
        lines += ["", f"skipped scenes ({len(info['skipped'])}, --skip-bad):"]
        lines += [f"  {name}: {rec['reason']}" for name, rec in info["skipped"].items()]
    for label, cols in info.get("ignored_columns", {}).items():
        lines.append(f"ignored columns of the {label} files: {', '.join(cols)}")
    if info["derived"]:
        lines += ["", f"{'missing-frame sets':<34} {'samples':<24} {'size':>10}"]
        for d in sorted(info["derived"], key=lambda d: (d["missing"]["drop"], Path(d["folder"]).name)):
            lines.append(f"{Path(d['folder']).name:<34} {', '.join(f'{k} {v:,}' for k, v in d['samples'].items()):<24} "
                         f"{_mb(d['size']):>10}")
    if info["runs"]:
        lines += ["", "run                  model   K  epochs   best  val minADE  val minFDE  val MR  "
                  "val minFDE K=6  val brier-minFDE K=6  best.pt by"]
        for r in info["runs"]:
            lines.append(f"{r['run']:<20} {r['ablation']:<6} {r.get('modes', 1):>2} {r['epochs_done']:>3}/{r['epochs']:<3} "
                         f"{_num(r['best_epoch'], 'd'):>5}  {_num(r['val_minADE'], '.3f'):>10}  "
                         f"{_num(r['val_minFDE'], '.3f'):>10}  {_num(r['val_MR'] and 100 * r['val_MR'], '.1f'):>6}  "
                         f"{_num(r.get('val_minFDE_k6'), '.3f'):>14}  {_num(r.get('val_brier_minFDE_k6'), '.3f'):>20}  "
                         f"{r['best_criterion']}")
    else:
        lines += ["", "runs: none (mftraj train OUT_DIR)"]
    if info["evaluations"]:
        lines += ["", "evaluation                     split  predictor                          K  minFDE K=1  "
                  "minFDE K=6  brier-minFDE K=6  scored"]
        for e in info["evaluations"]:
            for name, s in e["scores"].items():
                lines.append(f"{e['name']:<30} {e['split'] or '-':<6} {name:<34} {_num(s['k'], 'd'):>2}  "
                             f"{_num(s['minFDE_k1'], '.3f'):>10}  {_num(s['minFDE_k6'], '.3f'):>10}  "
                             f"{_num(s['brier_minFDE_k6'], '.3f'):>16}  {_num(s['n_scored'], 'd'):>6}")
    return "\n".join(lines)


def _num(v, fmt: str) -> str:
    return format(v, fmt) if v is not None else "-"


def write_report(out_dir: Path) -> Path:
    """``OUT_DIR/report.md``: every evaluation, robustness table, ablation table and figure of the folder."""
    out_dir = Path(out_dir)
    info = folder_info(out_dir)
    parts = [f"# mftraj report: {out_dir.name}", "", "```", format_info(info), "```", ""]
    folders = [out_dir] + [Path(d["folder"]) for d in info["derived"]]
    for folder in folders:
        prefix = "" if folder == out_dir else f"{folder.name}/"
        for md in sorted(folder.glob("eval/*/metrics.md")):
            parts += [f"## Evaluation {prefix}{md.parent.name}", "", md.read_text().strip(), ""]
            if (md.parent / "horizon.png").exists():
                parts += [f"![RMSE by horizon]({(md.parent / 'horizon.png').relative_to(out_dir)})", ""]
    for md in sorted(out_dir.glob("robustness/*/robustness.md")):
        parts += [f"## Robustness {md.parent.name}", "", md.read_text().strip(), "",
                  f"![robustness]({(md.parent / 'robustness.png').relative_to(out_dir)})", ""]
    for md in sorted(out_dir.glob("ablation/*/ablation.md")):
        parts += [f"## Ablation (paper Table 4) {md.parent.name}", "", md.read_text().strip(), ""]
    for sheet in sorted(out_dir.glob("plots/*/contact.png")):
        parts += [f"## Predictions {sheet.parent.name}", "", f"![{sheet.parent.name}]({sheet.relative_to(out_dir)})", ""]
    path = out_dir / "report.md"
    store.atomic_write_bytes(path, "\n".join(parts).encode())
    return path


def next_command(info: dict) -> str:
    """The command to run next on a folder (``mftraj info``'s last line): train a first model, score the
    newest run not yet evaluated, or collect everything into a report."""
    folder = shlex.quote(str(info["folder"]))
    if not info["runs"]:
        return f"next: mftraj train {folder} --run first   (or mftraj evaluate {folder}: the baselines alone)"
    scored = {e["name"] for e in info["evaluations"]}
    unscored = [r["run"] for r in info["runs"] if not any(n.startswith(f"{r['run']}-") for n in scored)]
    if unscored:
        return f"next: mftraj evaluate {folder} --run {shlex.quote(unscored[-1])}"
    return f"next: mftraj report {folder}   (every evaluation, table and figure in one page)"
