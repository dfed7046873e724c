"""``mftraj synth trajnet``: pedestrians crossing a plaza, written in the TrajNet text layout.

Not a crowd model: each pedestrian walks from one edge of a 24 m x 12 m plaza to the opposite one
at its own speed, its heading wandering a little, so that the files exercise the whole chain
(tests, examples) without any real rows. Seeded by ``cfg.seed``; one file per recording.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

FRAME_STEP = 10  # frame ids per annotation, as ETH/UCY
RATE_HZ = 2.5
WIDTH, DEPTH = 24.0, 12.0


def write(out_dir: Path, cfg) -> list[Path]:
    """Write ``cfg.n_recordings`` files of ``cfg.duration_s`` seconds each; return their paths."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for rec in range(cfg.n_recordings):
        rng = np.random.default_rng([cfg.seed, rec])
        steps = int(cfg.duration_s * RATE_HZ)
        rows = []
        for ped in range(1, int(cfg.duration_s * 0.8) + 1):  # about 0.8 pedestrians entering per second
            start = int(rng.integers(0, max(1, steps - 8)))
            left = rng.random() < 0.5
            pos = np.array([0.0 if left else WIDTH, rng.uniform(1.0, DEPTH - 1.0)])
            heading = (0.0 if left else np.pi) + rng.normal(0.0, 0.15)
            speed = rng.uniform(0.9, 1.6)
            for k in range(start, steps):
                if not (-0.5 <= pos[0] <= WIDTH + 0.5 and -0.5 <= pos[1] <= DEPTH + 0.5):
                    break
                rows.append((k * FRAME_STEP, ped, pos[0], pos[1]))
                heading += rng.normal(0.0, 0.05)
                pos = pos + speed / RATE_HZ * np.array([np.cos(heading), np.sin(heading)])
        rows.sort()
        path = out_dir / f"plaza_{rec:02d}.txt"
        path.write_text("".join(f"{f:.1f}\t{p:.1f}\t{x:.2f}\t{y:.2f}\n" for f, p, x, y in rows))
        paths.append(path)
    return paths
