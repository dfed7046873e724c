"""The behavior features of one scene over time: the picture a reader of the paper wants to see.

MFTraj's behavior module reads, per agent and frame, six centralities of the dynamic geometric graph
(degree, closeness, eigenvector, betweenness, power, Katz) as BMI (|J|), BTI (the rate of change) and
BCI (its second difference; docs/features.md). This plots, for the agent seen longest in one scene,
BMI and BTI of each centrality over time, with the spread of the scene's other agents behind it.

    mftraj synth ngsim raw --recordings 1 --duration-s 60 && mftraj preprocess ngsim raw out
    python docs/examples/feature_study.py out features.png
"""

import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import mftraj
import polars as pl

folder = mftraj.Folder(sys.argv[1])
png = sys.argv[2] if len(sys.argv) > 2 else "features.png"
lf = folder.features()  # a polars LazyFrame: nothing is read until .collect()
# the scene and agent with the most observed rows
top = (lf.filter(pl.col("observed")).group_by("scene", "agent").agg(pl.len()).sort("len", descending=True)
       .head(1).collect())
scene, agent = top["scene"][0], top["agent"][0]
rows = (lf.filter(pl.col("scene") == scene).with_columns(t_s=pl.col("frame") / folder.rate_hz)
        .select("agent", "t_s", *[pl.col(f"{kind}_{m}") for kind in ("bmi", "bti") for m in ("degree", "closeness",
                                   "eigenvector", "betweenness", "power", "katz")]).collect())
mine = rows.filter(pl.col("agent") == agent).sort("t_s")
others = rows.filter(pl.col("agent") != agent).group_by("t_s").agg(pl.all().exclude("agent").quantile(0.1).name.suffix("_lo"),
                                                               pl.all().exclude("agent").quantile(0.9).name.suffix("_hi")).sort("t_s")

measures = ("degree", "closeness", "eigenvector", "betweenness", "power", "katz")
fig, axes = plt.subplots(2, 6, figsize=(18, 5.5), dpi=100, sharex=True)
for col, m in enumerate(measures):
    for row, kind in enumerate(("bmi", "bti")):
        ax, c = axes[row, col], f"{kind}_{m}"
        ax.fill_between(others["t_s"], others[f"{c}_lo"], others[f"{c}_hi"], color="0.85", label="others, 10-90 %")
        ax.plot(mine["t_s"], mine[c], color="tab:red", lw=1.2, label=f"agent {agent}")
        ax.set_title(c, fontsize=9)
        ax.set_xlabel("time (s)") if row else None
axes[0, 0].legend(fontsize=7)
fig.suptitle(f"{folder.dataset}: behavior features in scene {scene}", fontsize=11)
fig.tight_layout()
fig.savefig(png)
print(f"{png}: {mine.height} frames of agent {agent} in scene {scene}, beside {rows['agent'].n_unique() - 1} others")
