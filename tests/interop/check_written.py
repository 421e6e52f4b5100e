#!/usr/bin/env python3
"""Checks that datasets written by act-data load in the real lerobot package with the same values.

    cargo run -p act-data --example write_check_dataset -- /tmp/act-written   # writes datasets + expected values
    /tmp/lerobot-venv/bin/python tests/interop/check_written.py /tmp/act-written

For every dataset under the folder, `LeRobotDataset` must load it, and every frame's numeric
features must equal the values act-data wrote (expected.safetensors), camera frames within codec
error for video and exactly for PNG.
"""

import sys
from pathlib import Path

import numpy as np
from safetensors.numpy import load_file

from lerobot.datasets.lerobot_dataset import LeRobotDataset


def check(root: Path) -> None:
    expected = load_file(str(root.parent / f"{root.name}.expected.safetensors"))
    ds = LeRobotDataset(f"act-rs/{root.name}", root=root, video_backend="pyav")
    assert len(ds) == int(expected["frames"][0]), (len(ds), expected["frames"])
    worst = 0.0
    for i in range(len(ds)):
        item = ds[i]
        for key in ds.meta.features:
            k = f"{i}/{key}"
            if k not in expected:
                continue
            got = item[key].numpy()
            want = expected[k]
            if key.startswith("observation.images."):
                got = np.round(got * 255).astype(np.int16)
                diff = np.abs(got - want.astype(np.int16))
                worst = max(worst, float(diff.mean()))
                if ds.meta.features[key]["dtype"] == "image":
                    assert diff.max() == 0, f"{root.name}[{i}] {key}: PNG frame differs"
                else:
                    assert diff.mean() < 3.0, f"{root.name}[{i}] {key}: mean abs {diff.mean()}"
            else:
                np.testing.assert_array_equal(got.reshape(want.shape), want, err_msg=f"{root.name}[{i}] {key}")
        assert item["task"] == ds.meta.tasks.iloc[int(item["task_index"])].name
    print(f"{root.name}: {len(ds)} frames load in LeRobot {ds.meta.info.codebase_version} with act-data's values "
          f"(worst camera mean abs diff {worst:.3f})")


def main() -> None:
    base = Path(sys.argv[1])
    roots = sorted(p for p in base.iterdir() if p.is_dir())
    assert roots, f"no datasets under {base}"
    for root in roots:
        check(root)


if __name__ == "__main__":
    main()
