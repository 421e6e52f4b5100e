#!/usr/bin/env python3
"""Builds small ALOHA HDF5 episodes in the original ACT layout with h5py (default settings, so
Debian's libhdf5 1.10 reads them), plus malformed ones for the error tests.

    /tmp/lerobot-venv/bin/python tests/interop/make_aloha_hdf5.py

tests/fixtures/aloha_hdf5/: episode_0.hdf5 (12 frames, float32, qvel, sim=True, control_freq=50)
and episode_1.hdf5 (17 frames, float64), each with two cameras (top 24x32, left_wrist 16x20).
aloha_hdf5.expected.safetensors holds every array as written (numbers cast to float32), keyed
`{episode}/{dataset path}`. tests/fixtures/aloha_hdf5_bad/<case>/episode_0.hdf5: a missing
/action, mismatched lengths, a wrong image rank.
"""

from pathlib import Path

import h5py
import numpy as np
from safetensors.numpy import save_file

OUT = Path(__file__).resolve().parent.parent / "fixtures"


def arrays(ep: int, t: int, dtype) -> dict:
    rng = np.random.default_rng(ep)
    k = np.arange(14)
    steps = np.arange(t)[:, None]
    qpos = (np.sin(0.2 * steps + k) * 0.8).astype(dtype)
    qvel = (np.cos(0.2 * steps + k) * 0.16).astype(dtype)
    action = (np.sin(0.2 * (steps + 1) + k) * 0.8).astype(dtype)
    yy, xx = np.mgrid[0:24, 0:32]
    top = np.stack([np.stack([(xx * 7 + i * 3 + ep * 40) % 256, (yy * 9 + i) % 256, (xx + yy) * 4 % 256], -1)
                    for i in range(t)]).astype(np.uint8)
    wrist = rng.integers(0, 256, size=(t, 16, 20, 3), dtype=np.uint8)
    return {"/observations/qpos": qpos, "/observations/qvel": qvel, "/action": action,
            "/observations/images/top": top, "/observations/images/left_wrist": wrist}


def write(path: Path, data: dict, attrs: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with h5py.File(path, "w") as f:
        for k, v in attrs.items():
            f.attrs[k] = v
        for name, arr in data.items():
            f.create_dataset(name, data=arr)


def main() -> None:
    good = OUT / "aloha_hdf5"
    expected = {}
    for ep, (t, dtype) in enumerate([(12, np.float32), (17, np.float64)]):
        data = arrays(ep, t, dtype)
        attrs = {"sim": True, "compress": False}
        if ep == 0:
            attrs["control_freq"] = 50
        write(good / f"episode_{ep}.hdf5", data, attrs)
        for name, arr in data.items():
            expected[f"{ep}{name}"] = arr.astype(np.float32) if arr.dtype != np.uint8 else arr
    save_file(expected, str(OUT / "aloha_hdf5.expected.safetensors"))

    bad = OUT / "aloha_hdf5_bad"
    d = arrays(0, 6, np.float32)
    write(bad / "missing_action" / "episode_0.hdf5", {k: v for k, v in d.items() if k != "/action"}, {"sim": True})
    d = arrays(0, 6, np.float32)
    d["/action"] = d["/action"][:5]
    write(bad / "mismatched_lengths" / "episode_0.hdf5", d, {"sim": True})
    d = arrays(0, 6, np.float32)
    d["/observations/images/top"] = d["/observations/images/top"][..., 0]
    write(bad / "wrong_image_rank" / "episode_0.hdf5", d, {"sim": True})
    print("wrote", good, bad)


if __name__ == "__main__":
    main()
