#!/usr/bin/env python3
"""Writes a benchmark recording like a real teleoperation bag: two JPEG cameras at 480x640 and
30 Hz (sensor_msgs/CompressedImage), joint states at 100 Hz and leader commands at 50 Hz, for
MINUTES minutes, as rosbag2 MCAP (zstd chunks, the ROS 2 default since Iron), rosbag2 SQLite
(`sqlite3`, uncompressed: Humble's default) or a ROS 1 bag (LZ4 chunks).

    /tmp/rosbags-venv/bin/python tests/interop/make_rosbag_bench.py /tmp/bench.mcapbag --minutes 2 --storage mcap
    cargo bench -p act-data --bench rosbag -- /tmp/bench.mcapbag
"""

import argparse
import io
from pathlib import Path

import numpy as np
from PIL import Image

from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import Writer as Writer2
from rosbags.rosbag2.enums import CompressionFormat, CompressionMode, StoragePlugin
from rosbags.typesys import Stores, get_typestore

S = 1_000_000_000


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("out", type=Path)
    p.add_argument("--minutes", type=float, default=2.0)
    p.add_argument("--storage", choices=["mcap", "sqlite3", "ros1"], default="mcap")
    a = p.parse_args()
    ros1 = a.storage == "ros1"
    ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    T = ts.types
    t0 = 1_700_000_000 * S
    dur = a.minutes * 60

    def header(ns):
        stamp = T["builtin_interfaces/msg/Time"](sec=ns // S, nanosec=ns % S)
        if ros1:
            return T["std_msgs/msg/Header"](seq=0, stamp=stamp, frame_id="cam")
        return T["std_msgs/msg/Header"](stamp=stamp, frame_id="cam")

    rows = []
    yy, xx = np.mgrid[0:480, 0:640]
    # Gradients under sensor-like noise: JPEGs of the size a real 480x640 camera gives (~50 KB).
    rng = np.random.default_rng(0)
    base = np.stack([xx % 256, yy % 256, (xx + yy) % 256], -1).astype(np.int16)
    base = np.clip(base + rng.normal(0, 6, base.shape), 0, 255).astype(np.uint8)
    for k in range(int(dur * 30)):
        for c, topic in enumerate(["/cam_high/image_raw/compressed", "/cam_wrist/image_raw/compressed"]):
            img = np.roll(base, 3 * k + 100 * c, axis=1)
            b = io.BytesIO()
            Image.fromarray(img).save(b, format="JPEG", quality=90)
            stamp = t0 + k * S // 30
            msg = T["sensor_msgs/msg/CompressedImage"](header=header(stamp), format="jpeg",
                                                         data=np.frombuffer(b.getvalue(), np.uint8))
            rows.append((stamp + 15_000_000, topic, "sensor_msgs/msg/CompressedImage", msg))
    names = [f"joint{j}" for j in range(14)]
    for k in range(int(dur * 100)):
        stamp = t0 + k * S // 100
        pos = np.sin(np.arange(14) + k / 100.0)
        msg = T["sensor_msgs/msg/JointState"](header=header(stamp), name=names, position=pos,
                                              velocity=np.cos(np.arange(14) + k / 100.0), effort=np.zeros(14))
        rows.append((stamp + 1_000_000, "/joint_states", "sensor_msgs/msg/JointState", msg))
    for k in range(int(dur * 50)):
        stamp = t0 + k * S // 50
        layout = T["std_msgs/msg/MultiArrayLayout"](dim=[], data_offset=0)
        msg = T["std_msgs/msg/Float64MultiArray"](layout=layout, data=np.sin(np.arange(14) + k / 50.0 + 0.1))
        rows.append((stamp, "/leader/command", "std_msgs/msg/Float64MultiArray", msg))
    rows.sort(key=lambda r: (r[0], r[1]))
    if ros1:
        w = Writer1(a.out)
        w.set_compression(Writer1.CompressionFormat.LZ4)
    elif a.storage == "sqlite3":
        w = Writer2(a.out, version=8, storage_plugin=StoragePlugin.SQLITE3)
    else:
        w = Writer2(a.out, version=9, storage_plugin=StoragePlugin.MCAP)
        w.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
    with w:
        conns = {}
        for log, topic, msgtype, msg in rows:
            if topic not in conns:
                conns[topic] = w.add_connection(topic, msgtype, typestore=ts)
            data = ts.serialize_ros1(msg, msgtype) if ros1 else ts.serialize_cdr(msg, msgtype)
            w.write(conns[topic], log, data)
    size = sum(f.stat().st_size for f in ([a.out] if a.out.is_file() else a.out.rglob("*")) if f.is_file())
    print(f"wrote {a.out}: {len(rows)} messages, {size / 1e6:.0f} MB, {dur:.0f} s")


if __name__ == "__main__":
    main()
