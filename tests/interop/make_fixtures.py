#!/usr/bin/env python3
"""Builds the small LeRobot datasets under tests/fixtures/ with the real `lerobot` package, and
records what `LeRobotDataset` returns for every frame, so the Rust tests can compare against it
without torch.

Run it in a throwaway virtualenv (Python >= 3.12):

    python3.12 -m venv /tmp/lerobot-venv
    /tmp/lerobot-venv/bin/pip install 'lerobot[dataset]==0.6.1'
    /tmp/lerobot-venv/bin/python tests/interop/make_fixtures.py

Fixtures (all at fps 10, chunk size 10 in the recorded samples):
- v30_mixed: one video camera (AV1 mp4) and one `image` camera (PNG in parquet), two tasks,
  episodes of 12, 7 and 20 frames, shard sizes tiny so data and videos span several files.
- v30_state: state-only (environment state + joint state), one file per kind, 2 episodes.
- v21_video: a v2.1 dataset (one parquet and one mp4 per episode, jsonl metadata) written here by
  hand in the v2.1 layout, and v21_video_v30: the same converted by lerobot's own v2.1 -> v3.0
  script. LeRobot 0.6.1 no longer reads v2.1, so the converted copy carries the expected values.

Each <name>.expected.safetensors holds, for frame i, `{i}/{key}` for every tensor of
`dataset[i]` with `delta_timestamps={"action": [k/fps for k < 10]}`; camera frames are stored as
uint8 (round(x*255)) to keep the files small. <name>.history.safetensors adds
deltas [-2, -1, 0] frames to every `observation.*` feature (n_obs_steps = 3).
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import save_file

from lerobot.datasets.lerobot_dataset import LeRobotDataset

HERE = Path(__file__).resolve().parent
OUT = HERE.parent / "fixtures"
FPS = 10
CHUNK = 10


def frame_image(h: int, w: int, ep: int, t: int, phase: int) -> np.ndarray:
    """A smooth moving gradient: compresses well, so codec error stays small."""
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    r = 128 + 100 * np.sin((x + 3 * t + 17 * ep) / 9.0)
    g = 128 + 100 * np.cos((y - 2 * t + phase) / 7.0)
    b = 64 + 2 * (x + y + 5 * t) % 128
    return np.stack([r, g, b], axis=-1).clip(0, 255).astype(np.uint8)


def state(ep: int, t: int, dim: int) -> np.ndarray:
    k = np.arange(dim, dtype=np.float32)
    return (np.sin(0.3 * t + k + ep) * (1 + 0.1 * k) + 0.05 * ep).astype(np.float32)


def dump_expected(root: Path, repo_id: str, out: Path, history: bool) -> None:
    deltas = {"action": [k / FPS for k in range(CHUNK)]}
    if history:
        meta = LeRobotDataset(repo_id, root=root, video_backend="pyav").meta
        for key in meta.features:
            if key.startswith("observation."):
                deltas[key] = [-2 / FPS, -1 / FPS, 0.0]
    ds = LeRobotDataset(repo_id, root=root, delta_timestamps=deltas, video_backend="pyav")
    tensors: dict[str, torch.Tensor] = {}
    for i in range(len(ds)):
        item = ds[i]
        for k, v in item.items():
            if not isinstance(v, torch.Tensor):
                continue
            if k.startswith("observation.images.") and not k.endswith("_is_pad"):
                v = (v * 255).round().clamp(0, 255).to(torch.uint8)
            tensors[f"{i}/{k}"] = v.contiguous()
    meta = {"frames": str(len(ds)), "chunk_size": str(CHUNK), "history": str(history)}
    save_file(tensors, str(out), metadata=meta)


def make_v30_mixed() -> None:
    root = OUT / "v30_mixed"
    features = {
        "observation.state": {"dtype": "float32", "shape": (6,), "names": [f"j{i}" for i in range(6)]},
        "action": {"dtype": "float32", "shape": (6,), "names": [f"j{i}" for i in range(6)]},
        "observation.images.top": {"dtype": "video", "shape": (64, 80, 3), "names": ["height", "width", "channels"]},
        "observation.images.wrist": {"dtype": "image", "shape": (32, 40, 3), "names": ["height", "width", "channels"]},
        "next.done": {"dtype": "bool", "shape": (1,), "names": None},
    }
    ds = LeRobotDataset.create(
        "act-rs/v30_mixed", fps=FPS, features=features, root=root, robot_type="test",
        use_videos=True, data_files_size_in_mb=0.002, video_files_size_in_mb=0.02,
    )
    for ep, (length, task) in enumerate([(12, "pick the cube"), (7, "place the cube"), (20, "pick the cube")]):
        for t in range(length):
            ds.add_frame({
                "observation.state": state(ep, t, 6),
                "action": state(ep, t + 1, 6),
                "observation.images.top": frame_image(64, 80, ep, t, 0),
                "observation.images.wrist": frame_image(32, 40, ep, t, 11),
                "next.done": np.array([t == length - 1]),
                "task": task,
            })
        ds.save_episode()
    ds.finalize()


def make_v30_state() -> None:
    root = OUT / "v30_state"
    features = {
        "observation.state": {"dtype": "float32", "shape": (14,), "names": {"motors": [f"m{i}" for i in range(14)]}},
        "observation.environment_state": {"dtype": "float32", "shape": (7,), "names": None},
        "action": {"dtype": "float32", "shape": (14,), "names": {"motors": [f"m{i}" for i in range(14)]}},
    }
    ds = LeRobotDataset.create("act-rs/v30_state", fps=FPS, features=features, root=root, use_videos=False)
    for ep, length in enumerate([15, 9]):
        for t in range(length):
            ds.add_frame({
                "observation.state": state(ep, t, 14),
                "observation.environment_state": state(ep + 5, t, 7),
                "action": state(ep, t + 1, 14),
                "task": "transfer the cube",
            })
        ds.save_episode()
    ds.finalize()


def make_v21_video() -> None:
    """A v2.1 dataset in the layout lerobot 0.3 wrote, built with HF datasets like it did."""
    import datasets
    from lerobot.datasets.compute_stats import compute_episode_stats

    root = OUT / "v21_video"
    if root.exists():
        shutil.rmtree(root)
    (root / "meta").mkdir(parents=True)
    h, w, dim = 64, 64, 4
    key = "observation.images.cam"
    features = {
        "observation.state": {"dtype": "float32", "shape": [dim], "names": None},
        "action": {"dtype": "float32", "shape": [dim], "names": None},
        key: {"dtype": "video", "shape": [h, w, 3], "names": ["height", "width", "channels"],
              "info": {"video.fps": float(FPS), "video.height": h, "video.width": w, "video.channels": 3,
                       "video.codec": "av1", "video.pix_fmt": "yuv420p", "video.is_depth_map": False,
                       "has_audio": False}},
        "timestamp": {"dtype": "float32", "shape": [1], "names": None},
        "frame_index": {"dtype": "int64", "shape": [1], "names": None},
        "episode_index": {"dtype": "int64", "shape": [1], "names": None},
        "index": {"dtype": "int64", "shape": [1], "names": None},
        "task_index": {"dtype": "int64", "shape": [1], "names": None},
    }
    hf_features = datasets.Features({
        "observation.state": datasets.Sequence(datasets.Value("float32"), length=dim),
        "action": datasets.Sequence(datasets.Value("float32"), length=dim),
        "timestamp": datasets.Value("float32"),
        "frame_index": datasets.Value("int64"),
        "episode_index": datasets.Value("int64"),
        "index": datasets.Value("int64"),
        "task_index": datasets.Value("int64"),
    })
    lengths = [8, 13]
    episodes, stats_lines, index = [], [], 0
    for ep, length in enumerate(lengths):
        st = np.stack([state(ep, t, dim) for t in range(length)])
        act = np.stack([state(ep, t + 2, dim) for t in range(length)])
        d = {
            "observation.state": st.tolist(), "action": act.tolist(),
            "timestamp": [t / FPS for t in range(length)], "frame_index": list(range(length)),
            "episode_index": [ep] * length, "index": list(range(index, index + length)), "task_index": [0] * length,
        }
        path = root / f"data/chunk-000/episode_{ep:06d}.parquet"
        path.parent.mkdir(parents=True, exist_ok=True)
        datasets.Dataset.from_dict(d, features=hf_features).to_parquet(str(path))
        vid = root / f"videos/chunk-000/{key}/episode_{ep:06d}.mp4"
        vid.parent.mkdir(parents=True, exist_ok=True)
        frames = np.stack([frame_image(h, w, ep, t, 5) for t in range(length)])
        with tempfile.TemporaryDirectory() as tmp:
            paths = []
            for t, f in enumerate(frames):
                from PIL import Image
                p = Path(tmp) / f"frame_{t:06d}.png"
                Image.fromarray(f).save(p)
                paths.append(str(p))
            subprocess.run(["ffmpeg", "-y", "-loglevel", "error", "-framerate", str(FPS), "-i", f"{tmp}/frame_%06d.png",
                            "-c:v", "libaom-av1", "-cpu-used", "8", "-g", "2", "-crf", "30", "-pix_fmt", "yuv420p", str(vid)],
                           check=True)
            ep_data = {k: np.array(v) for k, v in d.items()}
            ep_data[key] = paths
            ep_stats = compute_episode_stats(ep_data, features)
        stats_lines.append({"episode_index": ep, "stats": {k: {s: np.asarray(v).tolist() for s, v in fs.items()} for k, fs in ep_stats.items()}})
        episodes.append({"episode_index": ep, "tasks": ["stack the blocks"], "length": length})
        index += length
    info = {
        "codebase_version": "v2.1", "robot_type": "test", "total_episodes": len(lengths), "total_frames": index,
        "total_tasks": 1, "total_videos": len(lengths), "total_chunks": 1, "chunks_size": 1000, "fps": FPS,
        "splits": {"train": f"0:{len(lengths)}"},
        "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
        "video_path": "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4",
        "features": features,
    }
    (root / "meta/info.json").write_text(json.dumps(info, indent=4))
    (root / "meta/episodes.jsonl").write_text("".join(json.dumps(e) + "\n" for e in episodes))
    (root / "meta/tasks.jsonl").write_text(json.dumps({"task_index": 0, "task": "stack the blocks"}) + "\n")
    (root / "meta/episodes_stats.jsonl").write_text("".join(json.dumps(s) + "\n" for s in stats_lines))

    # Convert a copy with lerobot's own script; that copy is what LeRobotDataset can load.
    from lerobot.scripts.convert_dataset_v21_to_v30 import convert_dataset

    work = Path(tempfile.mkdtemp()) / "v21_video"
    shutil.copytree(root, work)
    convert_dataset("act-rs/v21_video", root=work, push_to_hub=False)
    dst = OUT / "v21_video_v30"
    if dst.exists():
        shutil.rmtree(dst)
    shutil.copytree(work, dst)


def main() -> None:
    OUT.mkdir(exist_ok=True)
    only = set(sys.argv[1:])
    makers = {"v30_mixed": make_v30_mixed, "v30_state": make_v30_state, "v21_video": make_v21_video}
    for name, make in makers.items():
        if only and name not in only:
            continue
        for d in [OUT / name, OUT / f"{name}_v30"]:
            if d.exists():
                shutil.rmtree(d)
        make()
        loadable = f"{name}_v30" if name == "v21_video" else name
        dump_expected(OUT / loadable, f"act-rs/{loadable}", OUT / f"{name}.expected.safetensors", history=False)
        dump_expected(OUT / loadable, f"act-rs/{loadable}", OUT / f"{name}.history.safetensors", history=True)
        print(f"wrote {name}")


if __name__ == "__main__":
    main()
