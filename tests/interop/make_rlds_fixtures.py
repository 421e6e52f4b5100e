"""Writes tests/fixtures/rlds_tfds: a small RLDS dataset written by TFDS's own builder, and
tests/fixtures/rlds_tfds.expected.safetensors + .json: what `tfds.builder_from_directory(...)
.as_dataset(split="train")` returns for it, step by step (and the JPEG camera decoded with
TensorFlow's accurate IDCT as well as its default fast one).

Three episodes of different lengths (7, 4, 11 steps), a 6-D state, two cameras (`image` as PNG,
`wrist_image` as JPEG), a 6-D action, a language instruction per episode, two shards.

Run with a throwaway venv (CI does not need TensorFlow):
    python3.12 -m venv /tmp/tfds-venv
    /tmp/tfds-venv/bin/pip install tensorflow-cpu tensorflow-datasets safetensors
    /tmp/tfds-venv/bin/python tests/interop/make_rlds_fixtures.py
"""

import json
import os
import shutil
import sys
from pathlib import Path

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")

import numpy as np
import tensorflow as tf
import tensorflow_datasets as tfds
from safetensors.numpy import save_file

tf.config.set_visible_devices([], "GPU")

ROOT = Path(__file__).resolve().parents[2]
OUT = ROOT / "tests" / "fixtures"
LENGTHS = [7, 4, 11]
H, W = 24, 32
TASKS = ["pick up the red cube", "put the cube in the bowl", "open the drawer"]
FPS = 10.0


def frames(ep: int, t: int, cam: int) -> np.ndarray:
    """A smooth image (JPEG-friendly) that changes with episode, step and camera."""
    y, x = np.mgrid[0:H, 0:W].astype(np.float32)
    r = 127 + 120 * np.sin(x / 5.0 + t * 0.7 + ep)
    g = 127 + 120 * np.cos(y / 4.0 - t * 0.3 + cam)
    b = 127 + 120 * np.sin((x + y) / 7.0 + ep * 0.5 + cam * 2)
    return np.stack([r, g, b], axis=-1).clip(0, 255).astype(np.uint8)


class ActRldsFixture(tfds.core.GeneratorBasedBuilder):
    """Three small episodes in the RLDS layout (Open X-Embodiment's step keys)."""

    VERSION = tfds.core.Version("1.0.0")
    RELEASE_NOTES = {"1.0.0": "act-rs test fixture."}

    def _info(self) -> tfds.core.DatasetInfo:
        return tfds.core.DatasetInfo(
            builder=self,
            description="act-rs RLDS test fixture",
            features=tfds.features.FeaturesDict(
                {
                    "steps": tfds.features.Dataset(
                        {
                            "observation": tfds.features.FeaturesDict(
                                {
                                    "state": tfds.features.Tensor(shape=(6,), dtype=np.float32),
                                    "image": tfds.features.Image(
                                        shape=(H, W, 3), dtype=np.uint8, encoding_format="png"
                                    ),
                                    "wrist_image": tfds.features.Image(
                                        shape=(H, W, 3), dtype=np.uint8, encoding_format="jpeg"
                                    ),
                                }
                            ),
                            "action": tfds.features.Tensor(shape=(6,), dtype=np.float32),
                            "reward": tfds.features.Scalar(dtype=np.float32),
                            "discount": tfds.features.Scalar(dtype=np.float32),
                            "is_first": tfds.features.Scalar(dtype=np.bool_),
                            "is_last": tfds.features.Scalar(dtype=np.bool_),
                            "is_terminal": tfds.features.Scalar(dtype=np.bool_),
                            "language_instruction": tfds.features.Text(),
                        }
                    ),
                    "episode_metadata": tfds.features.FeaturesDict(
                        {"file_path": tfds.features.Text()}
                    ),
                }
            ),
            metadata=tfds.core.MetadataDict(fps=FPS),
        )

    def _split_generators(self, dl_manager):
        return {"train": self._generate_examples()}

    def _generate_examples(self):
        for ep, n in enumerate(LENGTHS):
            steps = []
            for t in range(n):
                phase = t / max(n - 1, 1)
                state = np.array(
                    [np.sin(phase * 3 + ep + d) for d in range(6)], dtype=np.float32
                )
                action = np.array(
                    [np.cos(phase * 2 - ep + d * 0.5) for d in range(6)], dtype=np.float32
                )
                steps.append(
                    {
                        "observation": {
                            "state": state,
                            "image": frames(ep, t, 0),
                            "wrist_image": frames(ep, t, 1),
                        },
                        "action": action,
                        "reward": np.float32(1.0 if t == n - 1 else 0.0),
                        "discount": np.float32(1.0),
                        "is_first": t == 0,
                        "is_last": t == n - 1,
                        "is_terminal": t == n - 1,
                        "language_instruction": TASKS[ep],
                    }
                )
            yield f"episode_{ep}", {
                "steps": steps,
                "episode_metadata": {"file_path": f"/data/raw/episode_{ep}.hdf5"},
            }


def main() -> None:
    data_dir = Path("/tmp/act-rlds-fixture")
    shutil.rmtree(data_dir, ignore_errors=True)
    builder = ActRldsFixture(data_dir=str(data_dir))
    builder.download_and_prepare(
        download_config=tfds.download.DownloadConfig(num_shards=2),
    )
    src = Path(builder.data_dir)
    dst = OUT / "rlds_tfds"
    shutil.rmtree(dst, ignore_errors=True)
    shutil.copytree(src, dst)
    print("wrote", dst, sorted(p.name for p in dst.iterdir()))

    # What TFDS itself returns, read back from the copy.
    ds = tfds.builder_from_directory(str(dst)).as_dataset(split="train", shuffle_files=False)
    tensors, meta = {}, {"episodes": []}
    for i, episode in enumerate(tfds.as_numpy(ds)):
        steps = list(episode["steps"])
        key = f"episode_{i}"
        tensors[f"{key}/observation.state"] = np.stack([s["observation"]["state"] for s in steps])
        tensors[f"{key}/observation.images.image"] = np.stack(
            [s["observation"]["image"] for s in steps]
        )
        tensors[f"{key}/observation.images.wrist_image"] = np.stack(
            [s["observation"]["wrist_image"] for s in steps]
        )
        tensors[f"{key}/action"] = np.stack([s["action"] for s in steps])
        meta["episodes"].append(
            {
                "length": len(steps),
                "file_path": episode["episode_metadata"]["file_path"].decode(),
                "tasks": [s["language_instruction"].decode() for s in steps],
            }
        )
    # TFDS decodes JPEG with TensorFlow's default IDCT (INTEGER_FAST); the same frames with the
    # accurate IDCT, which other decoders (and act-data) implement, for a tight comparison.
    raw = tfds.builder_from_directory(str(dst)).as_dataset(
        split="train",
        shuffle_files=False,
        decoders={"steps": {"observation": {"wrist_image": tfds.decode.SkipDecoding()}}},
    )
    for i, episode in enumerate(tfds.as_numpy(raw)):
        tensors[f"episode_{i}/observation.images.wrist_image.accurate"] = np.stack(
            [
                tf.io.decode_jpeg(s["observation"]["wrist_image"], dct_method="INTEGER_ACCURATE").numpy()
                for s in episode["steps"]
            ]
        )
    save_file(tensors, str(OUT / "rlds_tfds.expected.safetensors"))
    (OUT / "rlds_tfds.expected.json").write_text(json.dumps(meta, indent=1) + "\n")
    print("episodes in TFDS's order:", [e["length"] for e in meta["episodes"]], file=sys.stderr)


if __name__ == "__main__":
    main()
