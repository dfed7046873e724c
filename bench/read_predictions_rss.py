"""Peak RSS of ``read_predictions`` alone on a folder of ``bench/evaluate.py --argoverse2`` (its
cached file of 6 modes), in a fresh process: the (scene, agent) -> source id lookup's share.

    python bench/read_predictions_rss.py /tmp/mftraj-bench-evaluate/av2-out-4000
"""

import resource
import sys
from pathlib import Path

from mftraj.model.predictions import read_predictions
from mftraj.model.reader import ShardReader

out = Path(sys.argv[1])
r = ShardReader(out)
base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
read_predictions(out / "bench-cv-predictions-k6.parquet", r, r.indices("val"))
print(f"{out.name}: peak RSS {base / 2**20:.3f} GB after opening the reader, "
      f"{resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20:.3f} GB after read_predictions")
