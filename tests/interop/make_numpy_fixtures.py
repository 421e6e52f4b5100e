#!/usr/bin/env python3
"""Writes the NumPy episode fixtures under tests/fixtures/numpy with numpy itself, and the values
act-data must import from them (expected.safetensors, `E/FEATURE`).

    /tmp/rosbags-venv/bin/python tests/interop/make_numpy_fixtures.py tests/fixtures/numpy

Episode 0 is `np.savez` (stored), episode 1 `np.savez_compressed` (deflate). Both hold `qpos`
(float64 [T, 3], to be renamed with --map qpos=observation.state), `action` (float32 [T, 2], in
Fortran order in episode 1), `observation.images.top` (uint8 [T, 4, 5, 3]), `observation.gripper`
(int16 [T]) and `notes` (not a feature: left out). bad/ holds a file with a NaN action.
"""

import shutil
import sys
from pathlib import Path

import numpy as np
from safetensors.numpy import save_file


def episode(e: int, t: int) -> dict:
    rng = np.random.default_rng(e)
    return {
        "qpos": rng.normal(size=(t, 3)),
        "action": rng.normal(size=(t, 2)).astype(np.float32),
        "observation.images.top": rng.integers(0, 256, size=(t, 4, 5, 3), dtype=np.uint8),
        "observation.gripper": rng.integers(-300, 300, size=(t,), dtype=np.int16),
        "notes": np.arange(3),
    }


def main() -> None:
    root = Path(sys.argv[1])
    if root.exists():
        shutil.rmtree(root)
    (root / "episodes").mkdir(parents=True)
    expected = {}
    for e, t in enumerate([7, 9]):
        arrays = episode(e, t)
        if e == 0:
            np.savez(root / "episodes" / f"episode_{e}.npz", **arrays)
        else:
            arrays_f = dict(arrays, action=np.asfortranarray(arrays["action"]))
            np.savez_compressed(root / "episodes" / f"episode_{e}.npz", **arrays_f)
        expected[f"{e}/observation.state"] = arrays["qpos"].astype(np.float32)
        expected[f"{e}/action"] = arrays["action"]
        expected[f"{e}/observation.gripper"] = arrays["observation.gripper"].astype(np.float32)[:, None]
        expected[f"{e}/observation.images.top"] = arrays["observation.images.top"]
    save_file(expected, str(root / "expected.safetensors"))
    (root / "bad").mkdir()
    bad = episode(0, 5)
    bad["action"][3, 1] = np.nan
    np.savez(root / "bad" / "episode_0.npz", **bad)
    print(f"wrote {root}")


if __name__ == "__main__":
    main()
