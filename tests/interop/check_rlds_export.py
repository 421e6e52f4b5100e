"""Checks `act-data export --to rlds` with the real TFDS: the exported directory loads through
`tfds.builder_from_directory(OUT).as_dataset(split="train")` (no act-rs installed), and every
step equals the LeRobot dataset it came from (read here with pyarrow): state and action exactly,
PNG frames exactly, JPEG frames within the codec's error, the task as language_instruction, the
is_first/is_last flags, discount 1, and fps and statistics in the metadata.

    /tmp/tfds-venv/bin/pip install tensorflow-cpu tensorflow-datasets pyarrow
    /tmp/tfds-venv/bin/python tests/interop/check_rlds_export.py $CARGO_TARGET_DIR/debug/act-data

The source is the RLDS fixture imported with PNG frames (`act-data convert --from rlds
tests/fixtures/rlds_tfds SRC --png`), so pyarrow reads the frames' PNG bytes directly.

With --time DIR it only times TFDS's own iteration over an RLDS directory (for the benchmark
in docs/benchmarks.md): `--time $CARGO_TARGET_DIR/bench-data/act-bench-rlds-50x400/rlds`.
"""

import argparse
import io
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")

import numpy as np
import pyarrow.parquet as pq
import tensorflow as tf
import tensorflow_datasets as tfds

tf.config.set_visible_devices([], "GPU")
ROOT = Path(__file__).resolve().parents[2]


def read_lerobot(root: Path):
    """Episodes of a LeRobot v3.0 dataset with PNG cameras: numeric columns, frames, tasks."""
    info = json.loads((root / "meta/info.json").read_text())
    tasks = pq.read_table(root / "meta/tasks.parquet").to_pandas()
    task_of = {int(r["task_index"]): str(i) for i, r in tasks.iterrows()}
    if "task" in tasks.columns:
        task_of = {int(r["task_index"]): r["task"] for _, r in tasks.iterrows()}
    tables = [pq.read_table(p).to_pandas() for p in sorted((root / "data").rglob("*.parquet"))]
    import pandas as pd

    df = pd.concat(tables).sort_values("index")
    cams = [k for k, f in info["features"].items() if f["dtype"] == "image"]
    episodes = []
    for e, g in df.groupby("episode_index", sort=True):
        ep = {
            "state": np.stack(g["observation.state"].to_numpy()).astype(np.float32),
            "action": np.stack(g["action"].to_numpy()).astype(np.float32),
            "tasks": [task_of[int(t)] for t in g["task_index"]],
        }
        for c in cams:
            ep[c] = np.stack(
                [tf.io.decode_png(cell["bytes"], channels=3).numpy() for cell in g[c]]
            )
        episodes.append(ep)
    return info, cams, episodes


def check(act_data: str, image_format: str, src: Path, work: Path) -> None:
    out = work / f"rlds_{image_format}"
    subprocess.run(
        [act_data, "export", "--to", "rlds", str(src), str(out), "--image-format", image_format],
        check=True,
    )
    info, cams, episodes = read_lerobot(src)
    builder = tfds.builder_from_directory(str(out))
    meta = json.loads((out / "metadata.json").read_text())
    assert meta["fps"] == info["fps"], (meta["fps"], info["fps"])
    assert "action" in meta["normalization_stats"], meta.keys()
    ds = builder.as_dataset(split="train", shuffle_files=False)
    got = list(tfds.as_numpy(ds))
    assert len(got) == len(episodes), (len(got), len(episodes))
    worst = 0.0
    for i, (g, want) in enumerate(zip(got, episodes)):
        steps = list(g["steps"])
        n = len(want["tasks"])
        assert len(steps) == n, (i, len(steps), n)
        state = np.stack([s["observation"]["state"] for s in steps])
        action = np.stack([s["action"] for s in steps])
        assert np.array_equal(state, want["state"]), f"episode {i}: state"
        assert np.array_equal(action, want["action"]), f"episode {i}: action"
        for c in cams:
            name = c.removeprefix("observation.images.").replace(".", "_")
            frames = np.stack([s["observation"][name] for s in steps])
            diff = np.abs(frames.astype(int) - want[c].astype(int))
            if image_format == "png":
                assert diff.max() == 0, f"episode {i} {c}: PNG frames differ by {diff.max()}"
            else:
                assert diff.mean() < 3.0 and diff.max() <= 64, (i, c, diff.mean(), diff.max())
                worst = max(worst, float(diff.mean()))
        assert [s["language_instruction"].decode() for s in steps] == want["tasks"], i
        assert [bool(s["is_first"]) for s in steps] == [t == 0 for t in range(n)], i
        assert [bool(s["is_last"]) for s in steps] == [t == n - 1 for t in range(n)], i
        assert all(float(s["discount"]) == 1.0 for s in steps), i
    print(
        f"{image_format}: {len(got)} episodes through tfds.builder_from_directory match"
        + (f" (JPEG mean error {worst:.2f} levels)" if image_format == "jpeg" else "")
    )


def time_iteration(directory: str) -> None:
    builder = tfds.builder_from_directory(directory)
    times = []
    for _ in range(3):
        t = time.perf_counter()
        frames = 0
        for ep in tfds.as_numpy(builder.as_dataset(split="train", shuffle_files=False)):
            for _s in ep["steps"]:
                frames += 1
        times.append(time.perf_counter() - t)
    times.sort()
    print(
        json.dumps(
            {
                "tfds_as_dataset_s": times,
                "frames": frames,
                "tfds_frames_per_s": frames / times[1],
                "tensorflow": tf.__version__,
                "tensorflow_datasets": tfds.__version__,
            }
        )
    )


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("act_data", nargs="?", help="the act-data binary")
    p.add_argument("--time", help="only time TFDS iterating this RLDS directory")
    a = p.parse_args()
    if a.time:
        time_iteration(a.time)
        return
    if not a.act_data:
        sys.exit("usage: check_rlds_export.py ACT_DATA_BINARY")
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        src = work / "lerobot"
        subprocess.run(
            [a.act_data, "convert", "--from", "rlds", str(ROOT / "tests/fixtures/rlds_tfds"), str(src), "--png"],
            check=True,
        )
        for fmt in ["png", "jpeg"]:
            check(a.act_data, fmt, src, work)


if __name__ == "__main__":
    main()
