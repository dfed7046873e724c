"""A K = 6 Argoverse 2 predictions file, scored against the released test annotations, on a real scenario.

The Argoverse 2 test split ships 50 observed steps per scenario; its focal tracks' futures come as a
separate annotations file (docs/predictions.md). This script builds that situation from one complete
real scenario (its first 50 steps as the test file, its focal track's 60 future steps as the
annotations), trains a small six-mode model on generated scenarios, and runs what you would run on
the real release: `mftraj predict` on the test files, then `mftraj evaluate --predictions --annotations`.

    python docs/examples/av2_predictions.py ../shared/data/argoverse2-scenario work/ [--minutes 0.2]
"""

import sys
from pathlib import Path

import mftraj
import polars as pl
from mftraj.pipeline.synth.argoverse2 import write_argoverse2

scenario, work = Path(sys.argv[1]), Path(sys.argv[2])
minutes = float(sys.argv[sys.argv.index("--minutes") + 1]) if "--minutes" in sys.argv else 2.0
real = pl.read_parquet(next(scenario.glob("scenario_*.parquet")))
sid = real["scenario_id"][0]

# the release: test/<id>/ holds steps 0..49 only; the annotations hold the focal track's steps 50..109
test = work / "raw" / "test" / sid
test.mkdir(parents=True, exist_ok=True)
real.filter(pl.col("timestep") < 50).with_columns(num_timestamps=pl.lit(50, pl.Int64)).write_parquet(
    test / f"scenario_{sid}.parquet")
focal = real.filter(pl.col("track_id") == real["focal_track_id"][0], pl.col("timestep") >= 50).sort("timestep")
pl.DataFrame({"scenario_id": [sid], "track_id": [focal["track_id"][0]], "is_focal_track": [True],
              "gt_trajectory_x": [focal["position_x"].to_list()], "gt_trajectory_y": [focal["position_y"].to_list()]}
             ).write_parquet(work / "test_annotations.parquet")
write_argoverse2(work / "raw", 60, seed=1, split_shares=(0.8, 0.2, 0.0))  # train/ and val/: generated stand-ins

mftraj.preprocess("av2", work / "raw", work / "out", progress=False)
small = mftraj.ModelConfig(n_modes=6, d_behavior=16, d_position=16, vrnn_hidden=16, vrnn_latent=4, d_ff=32, gn_groups=4)
mftraj.train(work / "out", small, mftraj.TrainConfig(epochs=3, max_minutes=minutes), run="k6", progress=False)
pred = mftraj.predict(work / "out" / "runs" / "k6" / "best.pt", work / "raw" / "test",
                      mftraj.PredictConfig(dataset="av2", output=work / "test_predictions.parquet"), progress=False)
print(f"{pred.path}: {pred.targets} focal track, {pred.modes} modes of {pred.steps} steps ({pred.rows} rows)")
res = mftraj.evaluate(work / "out", mftraj.EvaluateConfig(predictions=pred.path,
                                                          annotations=work / "test_annotations.parquet"), progress=False)
print((res.folder / "metrics.md").read_text())
print("leaderboard keys:", {k: round(res.metrics[k], 3) for k in ("minADE_k6", "minFDE_k6", "MR_k6", "brier_minFDE_k6")})
