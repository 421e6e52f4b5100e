#!/usr/bin/env python3
"""Writes the ROS bag fixtures under tests/fixtures/rosbag with the pure-Python `rosbags` library
(pinned; no ROS install), and the values a converter must produce from them, computed here from
the generating arrays (not by reading the bags back).

    python3 -m venv /tmp/rosbags-venv && /tmp/rosbags-venv/bin/pip install rosbags==0.11.9 numpy pillow safetensors
    /tmp/rosbags-venv/bin/python tests/interop/make_rosbag_fixtures.py tests/fixtures/rosbag

The same two episodes are written in every storage: ROS 1 `.bag` (uncompressed, and LZ4 and BZ2
chunks), rosbag2 with sqlite3 (plain and per-message zstd) and with MCAP (plain and zstd chunks),
and the MCAP files alone. Each episode carries:

- /joint_states  sensor_msgs/JointState, 50 Hz, header stamps on time but logged 1-3 ms late;
                 every 5th message lists the joints in another order; episode 1 has a 0.3 s hole.
- /gripper       std_msgs/Float32MultiArray, 50 Hz, no header (log time).
- /cmd           std_msgs/Float64MultiArray, 25 Hz (half the rate), no header (log time).
- /pose, /twist  geometry_msgs/PoseStamped and TwistStamped, 50 Hz.
- /cam/*         sensor_msgs/Image in rgb8, bgr8, rgba8, bgra8 and mono8, 25 Hz, logged 60 ms
                 late but stamped on time (the header clock must pair the right frame).
- /wrist/*       sensor_msgs/CompressedImage in JPEG and PNG, 25 Hz.
- /status        std_msgs/String and /depth sensor_msgs/Image in 16UC1, which cannot be mapped.

bad/ holds the error cases: a ROS 1 bag and an MCAP file cut in half, a camera whose frame size
changes, two topics that do not overlap in time, and a folder of one good and one truncated bag.

expected.safetensors holds, per episode E at 50 fps with MAPS below: `E/FEATURE` (the resampled
numbers, or the RGB frames [T, H, W, 3] for cameras), `E/dropped/TOPIC` (the ticks where TOPIC has
no message within 2 periods) and `E/log/FEATURE` (the same feature with `--time log`).
"""

import io
import shutil
import sys
from pathlib import Path

import numpy as np
from PIL import Image as PILImage
from safetensors.numpy import save_file

from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import Writer as Writer2
from rosbags.rosbag2.enums import CompressionFormat, CompressionMode, StoragePlugin
from rosbags.typesys import Stores, get_typestore

FPS = 50.0
MAX_GAP = 2.0 / FPS
DURATION = 1.0
W, H = 8, 6
JOINTS = ["shoulder", "elbow", "wrist"]
CAMERAS = {  # topic: (encoding, feature)
    "/cam/rgb": ("rgb8", "observation.images.rgb"),
    "/cam/bgr": ("bgr8", "observation.images.bgr"),
    "/cam/rgba": ("rgba8", "observation.images.rgba"),
    "/cam/bgra": ("bgra8", "observation.images.bgra"),
    "/cam/mono": ("mono8", "observation.images.mono"),
}
COMPRESSED = {"/wrist/jpeg": ("jpeg", "observation.images.wrist_jpeg"), "/wrist/png": ("png", "observation.images.wrist_png")}
# The --map arguments the expected values are for (tests/rosbag_import.rs passes the same).
MAPS = [
    ("/joint_states", "observation.state"),
    ("/gripper", "observation.state"),
    ("/joint_states.velocity", "observation.velocity"),
    ("/joint_states.effort", "observation.effort"),
    ("/pose", "observation.pose"),
    ("/twist", "observation.twist"),
    ("/cmd", "action"),
] + [(t, f) for t, (_, f) in {**CAMERAS, **COMPRESSED}.items()]

S = 1_000_000_000


def frame_rgb(k: int, cam: int) -> np.ndarray:
    """A frame whose pixels say which frame it is: R = 8k + cam, G by column, B by row."""
    img = np.zeros((H, W, 3), np.uint8)
    img[..., 0] = (8 * k + cam) % 256
    img[..., 1] = (np.arange(W) * 30)[None, :]
    img[..., 2] = (np.arange(H) * 40)[:, None]
    return img


def episode(e: int) -> dict:
    """The messages of episode e: topic -> list of (stamp_ns or None, log_ns, payload)."""
    rng = np.random.default_rng(e)
    t0 = (1_700_000_000 + 100 * e) * S
    out: dict = {}
    n50 = int(DURATION * 50) + 1
    js = []
    for k in range(n50):
        if e == 1 and 20 <= k < 35:
            continue  # the dropped stretch
        stamp = t0 + k * S // 50
        t = k / 50
        pos = np.array([np.sin(2 * np.pi * (0.5 + j) * t) + j for j in range(3)])
        vel = np.array([np.cos(2 * np.pi * (0.5 + j) * t) for j in range(3)])
        eff = np.array([0.1 * j + 0.01 * k for j in range(3)])
        order = [2, 0, 1] if k % 5 == 4 else [0, 1, 2]
        js.append((stamp, stamp + int(rng.integers(1, 4)) * 1_000_000, (order, pos, vel, eff)))
    out["/joint_states"] = js
    out["/gripper"] = [
        (None, t0 + k * S // 50 + 2_000_000, np.array([0.5 + 0.4 * np.sin(3 * k / 50)], np.float32))
        for k in range(n50)
    ]
    out["/cmd"] = [
        (None, t0 + 5_000_000 + k * S // 25, np.array([np.sin(k / 7), np.cos(k / 5), k / 25, -1.0]))
        for k in range(int(DURATION * 25) + 1)
    ]
    out["/pose"] = [
        (t0 + k * S // 50, t0 + k * S // 50 + 1_000_000,
         np.array([k * 0.01, 0.2, 0.3 - k * 0.001, 0.0, 0.0, np.sin(k / 40), np.cos(k / 40)]))
        for k in range(n50)
    ]
    out["/twist"] = [
        (t0 + k * S // 50, t0 + k * S // 50 + 1_000_000, np.array([0.1, -0.2 * k / 50, 0.3, 0.0, 0.05, k / 50]))
        for k in range(n50)
    ]
    out["/status"] = [(None, t0 + k * S // 2 + 3_000_000, f"step {k}") for k in range(3)]
    out["/depth"] = [(t0 + k * S // 5, t0 + k * S // 5, np.full((3, 4), 1000 + k, np.uint16)) for k in range(6)]
    n25 = int(DURATION * 25) + 1
    for c, topic in enumerate(list(CAMERAS) + list(COMPRESSED)):
        msgs = []
        for k in range(n25):
            stamp = t0 + 10_000_000 + k * S // 25
            msgs.append((stamp, stamp + 60_000_000, frame_rgb(k, c)))
        out[topic] = msgs
    return out


def stamp_of(ts, ns):
    Time = ts.types["builtin_interfaces/msg/Time"]
    return Time(sec=ns // S, nanosec=ns % S)


def header(ts, ns, ros1):
    Header = ts.types["std_msgs/msg/Header"]
    if ros1:
        return Header(seq=0, stamp=stamp_of(ts, ns), frame_id="base")
    return Header(stamp=stamp_of(ts, ns), frame_id="base")


def encode_raw(img: np.ndarray, enc: str) -> tuple[bytes, int]:
    if enc == "rgb8":
        return img.tobytes(), W * 3
    if enc == "bgr8":
        return img[..., ::-1].tobytes(), W * 3
    alpha = np.full((H, W, 1), 255, np.uint8)
    if enc == "rgba8":
        return np.concatenate([img, alpha], -1).tobytes(), W * 4
    if enc == "bgra8":
        return np.concatenate([img[..., ::-1], alpha], -1).tobytes(), W * 4
    if enc == "mono8":
        return img[..., 0].tobytes(), W
    raise ValueError(enc)


def seen_rgb(img: np.ndarray, enc: str) -> np.ndarray:
    """What a reader must store for a frame sent in `enc`: RGB, mono repeated in each channel."""
    if enc == "mono8":
        return np.repeat(img[..., :1], 3, -1)
    if enc == "jpeg":
        return np.asarray(PILImage.open(io.BytesIO(compress(img, "jpeg"))).convert("RGB"))
    return img


def compress(img: np.ndarray, fmt: str) -> bytes:
    b = io.BytesIO()
    if fmt == "jpeg":
        PILImage.fromarray(img).save(b, format="JPEG", quality=95)
    else:
        PILImage.fromarray(img).save(b, format="PNG")
    return b.getvalue()


def message(ts, topic, stamp, payload, ros1):
    """The typed message of one payload."""
    T = ts.types
    if topic == "/joint_states":
        order, pos, vel, eff = payload
        return "sensor_msgs/msg/JointState", T["sensor_msgs/msg/JointState"](
            header=header(ts, stamp, ros1), name=[JOINTS[i] for i in order],
            position=pos[order], velocity=vel[order], effort=eff[order])
    if topic in ("/gripper", "/cmd"):
        kind = "Float32MultiArray" if topic == "/gripper" else "Float64MultiArray"
        layout = T["std_msgs/msg/MultiArrayLayout"](
            dim=[T["std_msgs/msg/MultiArrayDimension"](label="x", size=len(payload), stride=len(payload))],
            data_offset=0)
        return f"std_msgs/msg/{kind}", T[f"std_msgs/msg/{kind}"](layout=layout, data=payload)
    if topic == "/pose":
        p = payload
        pose = T["geometry_msgs/msg/Pose"](
            position=T["geometry_msgs/msg/Point"](x=p[0], y=p[1], z=p[2]),
            orientation=T["geometry_msgs/msg/Quaternion"](x=p[3], y=p[4], z=p[5], w=p[6]))
        return "geometry_msgs/msg/PoseStamped", T["geometry_msgs/msg/PoseStamped"](header=header(ts, stamp, ros1), pose=pose)
    if topic == "/twist":
        p = payload
        V = T["geometry_msgs/msg/Vector3"]
        twist = T["geometry_msgs/msg/Twist"](linear=V(x=p[0], y=p[1], z=p[2]), angular=V(x=p[3], y=p[4], z=p[5]))
        return "geometry_msgs/msg/TwistStamped", T["geometry_msgs/msg/TwistStamped"](header=header(ts, stamp, ros1), twist=twist)
    if topic == "/status":
        return "std_msgs/msg/String", T["std_msgs/msg/String"](data=payload)
    if topic == "/depth":
        return "sensor_msgs/msg/Image", T["sensor_msgs/msg/Image"](
            header=header(ts, stamp, ros1), height=payload.shape[0], width=payload.shape[1], encoding="16UC1",
            is_bigendian=0, step=payload.shape[1] * 2, data=np.frombuffer(payload.tobytes(), np.uint8))
    if topic in CAMERAS:
        enc = CAMERAS[topic][0]
        if payload.shape[:2] != (H, W):  # the size-change case: raw rgb8 of any size
            h, w = payload.shape[:2]
            return "sensor_msgs/msg/Image", T["sensor_msgs/msg/Image"](
                header=header(ts, stamp, ros1), height=h, width=w, encoding="rgb8", is_bigendian=0, step=w * 3,
                data=np.frombuffer(payload.tobytes(), np.uint8))
        data, step = encode_raw(payload, enc)
        return "sensor_msgs/msg/Image", T["sensor_msgs/msg/Image"](
            header=header(ts, stamp, ros1), height=H, width=W, encoding=enc, is_bigendian=0, step=step,
            data=np.frombuffer(data, np.uint8))
    if topic in COMPRESSED:
        fmt = COMPRESSED[topic][0]
        return "sensor_msgs/msg/CompressedImage", T["sensor_msgs/msg/CompressedImage"](
            header=header(ts, stamp, ros1), format=fmt, data=np.frombuffer(compress(payload, fmt), np.uint8))
    raise ValueError(topic)


def ordered(msgs: dict):
    """Every message of an episode in log-time order, as a recorder writes them."""
    rows = [(log, topic, stamp, payload) for topic, ms in msgs.items() for stamp, log, payload in ms]
    rows.sort(key=lambda r: (r[0], r[1]))
    return rows


def write_ros1(path: Path, msgs: dict, compression=None) -> None:
    ts = get_typestore(Stores.ROS1_NOETIC)
    w = Writer1(path)
    if compression is not None:
        w.set_compression(compression)
    with w:
        conns = {}
        for log, topic, stamp, payload in ordered(msgs):
            msgtype, msg = message(ts, topic, stamp, payload, True)
            if topic not in conns:
                conns[topic] = w.add_connection(topic, msgtype, typestore=ts)
            w.write(conns[topic], log, ts.serialize_ros1(msg, msgtype))


def write_ros2(path: Path, msgs: dict, storage, compression=CompressionMode.NONE) -> None:
    ts = get_typestore(Stores.ROS2_HUMBLE)
    w = Writer2(path, version=9, storage_plugin=storage)
    if compression != CompressionMode.NONE:
        w.set_compression(compression, CompressionFormat.ZSTD)
    with w:
        conns = {}
        for log, topic, stamp, payload in ordered(msgs):
            msgtype, msg = message(ts, topic, stamp, payload, False)
            if topic not in conns:
                conns[topic] = w.add_connection(topic, msgtype, typestore=ts)
            w.write(conns[topic], log, ts.serialize_cdr(msg, msgtype))


# The reference clock, from the generating arrays.

def times_of(msgs: dict, topic: str, log: bool) -> np.ndarray:
    return np.array([(l if (log or s is None) else s) for s, l, _ in msgs[topic]], np.int64)


def numbers_of(msgs: dict, topic: str, field: str) -> np.ndarray:
    rows = []
    for _, _, p in msgs[topic]:
        if topic == "/joint_states":
            _, pos, vel, eff = p  # already in the first message's (the canonical) order
            rows.append({"position": pos, "velocity": vel, "effort": eff}[field])
        else:
            rows.append(np.asarray(p, np.float64))
    return np.array(rows, np.float64)


def grid(msgs: dict, topics: list[str], log: bool) -> np.ndarray:
    start = max(times_of(msgs, t, log)[0] for t in topics)
    end = min(times_of(msgs, t, log)[-1] for t in topics)
    n = int(np.floor((end - start) * FPS / S + 1e-9)) + 1
    return np.array([start + round(k * S / FPS) for k in range(n)], np.int64)


def interpolate(t: np.ndarray, v: np.ndarray, ticks: np.ndarray) -> np.ndarray:
    out = np.empty((len(ticks), v.shape[1]))
    for i, x in enumerate(ticks):
        j = np.searchsorted(t, x, side="right") - 1
        if j >= len(t) - 1:
            out[i] = v[-1]
        else:
            a = (x - t[j]) / (t[j + 1] - t[j])
            out[i] = v[j] + (v[j + 1] - v[j]) * a
    return out


def nearest(t: np.ndarray, ticks: np.ndarray) -> np.ndarray:
    j = np.clip(np.searchsorted(t, ticks), 1, len(t) - 1)
    left = ticks - t[j - 1] <= t[j] - ticks
    return np.where(left, j - 1, j)


def expected(msgs: dict, log: bool) -> dict:
    topics = sorted({m.split(".")[0] for m, _ in MAPS})
    ticks = grid(msgs, topics, log)
    out: dict = {}
    for spec, feature in MAPS:
        topic, _, field = spec.partition(".")
        t = times_of(msgs, topic, log)
        if feature.startswith("observation.images."):
            enc = {**CAMERAS, **COMPRESSED}[topic][0]
            frames = [seen_rgb(msgs[topic][i][2], enc) for i in nearest(t, ticks)]
            out[feature] = np.stack(frames).astype(np.uint8)
        else:
            v = interpolate(t, numbers_of(msgs, topic, field or "position"), ticks).astype(np.float32)
            out[feature] = np.concatenate([out[feature], v], 1) if feature in out else v
    for topic in topics:
        t = times_of(msgs, topic, log)
        dist = np.abs(t[nearest(t, ticks)] - ticks)
        out[f"dropped{topic}"] = np.nonzero(dist > int(round(MAX_GAP * S)))[0].astype(np.int64)
    return out


def main() -> None:
    root = Path(sys.argv[1])
    if root.exists():
        shutil.rmtree(root)
    root.mkdir(parents=True)
    eps = [episode(0), episode(1)]
    tensors: dict = {}
    for e, msgs in enumerate(eps):
        for k, v in expected(msgs, False).items():
            tensors[f"{e}/{k}"] = v
        for k, v in expected(msgs, True).items():
            tensors[f"{e}/log/{k}"] = v
        tensors[f"{e}/frames"] = np.array([len(expected(msgs, False)["action"])], np.int64)
    save_file(tensors, str(root / "expected.safetensors"))

    for e, msgs in enumerate(eps):
        (root / "ros1").mkdir(exist_ok=True)
        write_ros1(root / "ros1" / f"ep_{e:03}.bag", msgs)
        (root / "ros1_compressed").mkdir(exist_ok=True)
        fmt = Writer1.CompressionFormat.LZ4 if e == 0 else Writer1.CompressionFormat.BZ2
        write_ros1(root / "ros1_compressed" / f"ep_{e:03}.bag", msgs, fmt)
        (root / "ros2_sqlite3").mkdir(exist_ok=True)
        write_ros2(root / "ros2_sqlite3" / f"ep_{e:03}", msgs, StoragePlugin.SQLITE3,
                   CompressionMode.MESSAGE if e == 1 else CompressionMode.NONE)
        (root / "ros2_mcap").mkdir(exist_ok=True)
        write_ros2(root / "ros2_mcap" / f"ep_{e:03}", msgs, StoragePlugin.MCAP,
                   CompressionMode.STORAGE if e == 1 else CompressionMode.NONE)
        (root / "mcap").mkdir(exist_ok=True)
        mcap = next((root / "ros2_mcap" / f"ep_{e:03}").glob("*.mcap"))
        shutil.copy(mcap, root / "mcap" / f"ep_{e:03}.mcap")
    # A truncated bag and one with a corrupt record, for the error paths.
    bad = root / "bad"
    bad.mkdir()
    data = (root / "ros1" / "ep_000.bag").read_bytes()
    (bad / "truncated.bag").write_bytes(data[: len(data) // 2])
    mdata = (root / "mcap" / "ep_000.mcap").read_bytes()
    (bad / "truncated.mcap").write_bytes(mdata[: len(mdata) // 2])
    t0 = 1_700_000_000 * S
    resized = {
        "/joint_states": eps[0]["/joint_states"],
        "/cam/rgb": [(t0 + k * S // 25, t0 + k * S // 25, np.zeros((H if k < 10 else H * 2, W, 3), np.uint8))
                     for k in range(26)],
    }
    write_ros2(bad / "size_change", resized, StoragePlugin.MCAP)
    apart = {
        "/joint_states": [m for m in eps[0]["/joint_states"] if m[0] < t0 + S // 2],
        "/cmd": [m for m in eps[0]["/cmd"] if m[1] > t0 + 6 * S // 10],
    }
    write_ros1(bad / "no_overlap.bag", apart)
    (bad / "mixed").mkdir()
    shutil.copy(root / "ros1" / "ep_000.bag", bad / "mixed" / "a.bag")
    shutil.copy(bad / "truncated.bag", bad / "mixed" / "b.bag")
    print(f"wrote {root}: {sum(f.stat().st_size for f in root.rglob('*') if f.is_file())} bytes")


if __name__ == "__main__":
    main()
