#!/usr/bin/env python3
"""LeRobot's side of the batch-assembly benchmark: samples per second of `LeRobotDataset` +
torch DataLoader (batch 8, chunk 100, shuffled) on a dataset written by act-data's benchmark
(cargo bench -p act-data --bench batch). Also shows that a dataset act-data wrote loads in LeRobot.

    /tmp/lerobot-venv/bin/python tests/interop/bench_lerobot_loader.py $CARGO_TARGET_DIR/bench-data/act-bench-96x128
"""

import statistics
import sys
import time

import torch

from lerobot.datasets.lerobot_dataset import LeRobotDataset


def main() -> None:
    root = sys.argv[1]
    workers = int(sys.argv[2]) if len(sys.argv) > 2 else 2
    meta = LeRobotDataset("act-rs/bench", root=root).meta
    deltas = {"action": [i / meta.fps for i in range(100)]}
    ds = LeRobotDataset("act-rs/bench", root=root, delta_timestamps=deltas, video_backend="pyav")
    loader = torch.utils.data.DataLoader(ds, batch_size=8, shuffle=True, num_workers=workers, drop_last=True,
                                         persistent_workers=workers > 0)
    rates = []
    for _ in range(3):
        t = time.perf_counter()
        n = 0
        for batch in loader:
            n += batch["action"].shape[0]
        rates.append(n / (time.perf_counter() - t))
    print(f"lerobot DataLoader {root}: median {statistics.median(rates):.1f} samples/s over 3 epochs "
          f"(batch 8, chunk 100, {workers} workers, torch {torch.__version__})")


if __name__ == "__main__":
    main()
