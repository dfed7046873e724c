"""The ablation table (paper Table 4) and the missing-frame robustness table (Table 1), from Python,
each model trained with several seeds: every cell is the mean over the seeds beside their spread,
next to the paired interval of the linear fit's error minus the model's. On the validation splits
here a seed alone moves minFDE by tenths of a metre, more than most differences these tables are read for.

The same from the command line: `mftraj ablate OUT --seeds 3` and `mftraj robustness OUT --run F --seeds 3`.

    mftraj synth ngsim raw --recordings 1 --duration-s 60 && mftraj preprocess ngsim raw out
    python docs/examples/seed_tables.py out [--seeds 3] [--epochs 10] [--minutes 5] [--small]
"""

import sys

from mftraj.config import ModelConfig, TrainConfig
from mftraj.flows.robustness import run_robustness
from mftraj.flows.run import run_ablation


def arg(name: str, default: str) -> str:
    return sys.argv[sys.argv.index(name) + 1] if name in sys.argv else default


out, seeds = sys.argv[1], int(arg("--seeds", "3"))
train = TrainConfig(epochs=int(arg("--epochs", "10")), max_minutes=float(arg("--minutes", "5")), batch_size=32)
# --small: a quarter-width network, for trying the script in seconds (the default: the paper's widths)
model = (ModelConfig(d_behavior=16, d_position=16, vrnn_hidden=16, vrnn_latent=4, n_heads=2, lin_k=4, d_ff=32,
                     gn_groups=4) if "--small" in sys.argv else ModelConfig())

# models A-F (here the full model F and A, without the behavior module), each with seeds 0..seeds-1
ablation = run_ablation(out, train, ("A", "F"), model_cfg=model, split="val", seeds=seeds, progress=False)
print((ablation.folder / "ablation.md").read_text())

# the full model's seeds (ablation-F, ablation-F-s1, ...) scored with 0, 3 and 5 of the observed steps dropped
robust = run_robustness(out, "ablation-F", drops=(0, 3, 5), split="val", seeds=seeds, progress=False)
print((robust.folder / "robustness.md").read_text())
