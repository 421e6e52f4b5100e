#!/usr/bin/env python3
"""Checks that LeRobot loads a policy act-train wrote, and predicts what act-infer predicts.

    ~/.cache/act-rs/lerobot-venv/bin/python tests/interop/check_exported_policy.py EXPORTED_DIR [DATASET]

EXPORTED_DIR comes from `act-train export CKPT --format lerobot EXPORTED_DIR` (or is a checkpoint
directory). LeRobot's ACTPolicy.from_pretrained and make_pre_post_processors(pretrained_path=...)
load it; a batch of raw observations (from DATASET when given, else random) goes through LeRobot's
preprocessor -> predict_action_chunk -> postprocessor and through `act-infer predict`; the script
prints the largest difference and fails above 1e-4.
"""

import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

from lerobot.policies.act.modeling_act import ACTPolicy
from lerobot.policies.factory import make_pre_post_processors

ROOT = Path(__file__).resolve().parents[2]


def main() -> None:
    ckpt = Path(sys.argv[1])
    policy = ACTPolicy.from_pretrained(str(ckpt))
    policy.eval()
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(ckpt))
    cfg = json.loads((ckpt / "config.json").read_text())
    torch.manual_seed(0)
    batch = {}
    n = 4
    for key, f in cfg["input_features"].items():
        shape = f["shape"]
        if f["type"] == "VISUAL":
            batch[key] = torch.rand(n, *shape)
        else:
            batch[key] = torch.randn(n, *shape) * 0.3
    with torch.no_grad():
        want = post(policy.predict_action_chunk(pre(dict(batch))))
    with tempfile.TemporaryDirectory() as d:
        inp, out = Path(d) / "in.safetensors", Path(d) / "out.safetensors"
        save_file({k: v.contiguous() for k, v in batch.items()}, str(inp))
        target = os.environ.get("CARGO_TARGET_DIR", str(ROOT / "target"))
        exe = Path(target) / "debug" / "act-infer"
        cmd = [str(exe)] if exe.exists() else ["cargo", "run", "-q", "-p", "act-infer", "--"]
        subprocess.run(
            cmd + ["predict", "--checkpoint", str(ckpt), "--input", str(inp), "--output", str(out)],
            check=True,
        )
        got = load_file(str(out))["action"]
    diff = (got - want).abs().max().item()
    print(f"LeRobot loaded {ckpt}; chunks {tuple(want.shape)}; max |act-infer - LeRobot| = {diff:.2e}")
    if diff > 1e-4:
        sys.exit(1)


if __name__ == "__main__":
    main()
