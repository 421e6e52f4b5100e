#!/usr/bin/env python3
"""Checks that datasets act-data converted from the ROS bag fixtures load in the real lerobot
package with the values tests/interop/make_rosbag_fixtures.py computed from the arrays it wrote.

    M="--map /joint_states=observation.state --map /gripper=observation.state \
       --map /joint_states.velocity=observation.velocity --map /joint_states.effort=observation.effort \
       --map /pose=observation.pose --map /twist=observation.twist --map /cmd=action \
       --map /cam/rgb=observation.images.rgb --map /cam/bgr=observation.images.bgr \
       --map /cam/rgba=observation.images.rgba --map /cam/bgra=observation.images.bgra \
       --map /cam/mono=observation.images.mono --map /wrist/jpeg=observation.images.wrist_jpeg \
       --map /wrist/png=observation.images.wrist_png"
    for s in ros1 ros2_sqlite3 ros2_mcap; do
      act-data convert --from rosbag tests/fixtures/rosbag/$s /tmp/rosbag-check/$s --fps 50 $M
      act-data convert --from rosbag tests/fixtures/rosbag/$s /tmp/rosbag-check/$s-png --fps 50 --png $M
    done
    /tmp/lerobot-venv/bin/python tests/interop/check_rosbag_import.py tests/fixtures/rosbag/expected.safetensors /tmp/rosbag-check/*

Numbers must match to 1e-6; PNG frames exactly (JPEG-sent ones within a mean of 1 level: a JPEG has no one
decoded image). Video frames only load with their shape and within 16 levels on average: the
fixtures' 8x6 frames of sharp gradients are AV1's worst case (about 9 levels at crf 30), so the
PNG datasets are the ones that check which frame each tick took.
"""

import sys
from pathlib import Path

import numpy as np
from safetensors.numpy import load_file

from lerobot.datasets.lerobot_dataset import LeRobotDataset


def check(root: Path, expected: dict) -> None:
    ds = LeRobotDataset(f"act-rs/{root.name}", root=root, video_backend="pyav")
    worst = 0.0
    for e in range(ds.meta.total_episodes):
        lo = int(ds.meta.episodes["dataset_from_index"][e])
        hi = int(ds.meta.episodes["dataset_to_index"][e])
        assert hi - lo == int(expected[f"{e}/frames"][0]), (root.name, e, hi - lo)
        for i in range(lo, hi):
            item = ds[i]
            k = i - lo
            for key in ds.meta.features:
                want = expected.get(f"{e}/{key}")
                if want is None:
                    continue
                got = item[key].numpy()
                if key.startswith("observation.images."):
                    got = np.round(got.transpose(1, 2, 0) * 255).astype(np.int16)
                    diff = np.abs(got - want[k].astype(np.int16))
                    if ds.meta.features[key]["dtype"] == "image":
                        ok = diff.mean() <= 1.0 and diff.max() <= 6 if key.endswith("jpeg") else diff.max() == 0
                        assert ok, f"{root.name}[{i}] {key}: PNG frame off by {diff.mean():.2f} (max {diff.max()})"
                    else:
                        worst = max(worst, float(diff.mean()))
                        assert diff.mean() < 16.0, f"{root.name}[{i}] {key}: mean abs {diff.mean()}"
                else:
                    np.testing.assert_allclose(got, want[k], rtol=1e-6, atol=1e-6, err_msg=f"{root.name}[{i}] {key}")
    print(f"{root.name}: {len(ds)} frames of {ds.meta.total_episodes} episodes load in LeRobot "
          f"{getattr(ds.meta.info, 'codebase_version', None) or ds.meta.info['codebase_version']} with the bags' values (worst video frame mean abs {worst:.3f})")


def main() -> None:
    expected = load_file(sys.argv[1])
    for root in sys.argv[2:]:
        if Path(root).is_dir():
            check(Path(root), expected)


if __name__ == "__main__":
    main()
