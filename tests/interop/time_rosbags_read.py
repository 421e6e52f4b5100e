#!/usr/bin/env python3
"""The Python reference for `cargo bench -p act-data --bench rosbag`: the same bag read with the
`rosbags` library (AnyReader), the same four topics deserialized, and every JPEG decoded with
Pillow, single-threaded as a Python converter would. Medians of RUNS, in seconds.

    /tmp/rosbags-venv/bin/python tests/interop/time_rosbags_read.py /tmp/bench_mcap [RUNS]
"""

import io
import statistics
import sys
import time
from pathlib import Path

import numpy as np
from PIL import Image

from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

TOPICS = ["/joint_states", "/leader/command", "/cam_high/image_raw/compressed", "/cam_wrist/image_raw/compressed"]


def run(path: Path, decode: bool) -> tuple[float, int]:
    t = time.perf_counter()
    images = 0
    with AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as r:
        conns = [c for c in r.connections if c.topic in TOPICS]
        for conn, _, raw in r.messages(connections=conns):
            if not decode:
                continue
            msg = r.deserialize(raw, conn.msgtype)
            if conn.msgtype.endswith("CompressedImage"):
                np.asarray(Image.open(io.BytesIO(msg.data.tobytes())).convert("RGB"))
                images += 1
    return time.perf_counter() - t, images


def main() -> None:
    path = Path(sys.argv[1])
    runs = int(sys.argv[2]) if len(sys.argv) > 2 else 3
    read = [run(path, False)[0] for _ in range(runs)]
    timed = [run(path, True) for _ in range(runs)]
    images = timed[0][1]
    frames = images // 2
    r, d = statistics.median(read), statistics.median(t for t, _ in timed)
    print(f"{path}: rosbags read {r:.2f} s ({frames / r:.0f} frames/s), "
          f"read + deserialize + decode {d:.2f} s ({frames / d:.0f} frames/s; {images} JPEGs); medians of {runs}")


if __name__ == "__main__":
    main()
