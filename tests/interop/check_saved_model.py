#!/usr/bin/env python3
"""Loads an ACT saved by act-rs (model/examples/export_for_lerobot.rs) into LeRobot's ACTPolicy,
strictly (every name and shape), and checks LeRobot predicts the same actions as act-rs.

    cargo run -p act-model --example export_for_lerobot -- /tmp/act-export
    /tmp/lerobot-venv/bin/python tests/interop/check_saved_model.py /tmp/act-export
"""

import json
import sys
from pathlib import Path

import torch
from safetensors.torch import load_file

from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.policies.act.configuration_act import ACTConfig
from lerobot.policies.act.modeling_act import ACTPolicy


def main() -> None:
    d = Path(sys.argv[1])
    c = json.loads((d / "config.json").read_text())
    f = c.pop("features")
    inputs = {"observation.state": PolicyFeature(type=FeatureType.STATE, shape=(f["state_dim"],))}
    for cam in f["cameras"]:
        inputs[cam] = PolicyFeature(type=FeatureType.VISUAL, shape=(3, 64, 64))
    outputs = {"action": PolicyFeature(type=FeatureType.ACTION, shape=(f["action_dim"],))}
    keep = {k: c[k] for k in ["chunk_size", "n_action_steps", "dim_model", "n_heads", "dim_feedforward",
                              "n_encoder_layers", "n_decoder_layers", "n_vae_encoder_layers", "latent_dim",
                              "dropout", "kl_weight", "pre_norm", "use_vae"]}
    cfg = ACTConfig(input_features=inputs, output_features=outputs, pretrained_backbone_weights=None,
                    device="cpu", **keep)
    policy = ACTPolicy(cfg)
    policy.load_state_dict(load_file(str(d / "model.safetensors")), strict=True)
    policy.eval()
    io = load_file(str(d / "io.safetensors"))
    batch = {"observation.state": io["observation.state"], "observation.images": [io["observation.images.top"]]}
    with torch.no_grad():
        actions = policy.model(batch)[0]
    err = (actions - io["actions"]).abs().max().item()
    assert err < 1e-4, err
    print(f"LeRobot ACTPolicy loaded act-rs's model.safetensors strictly; actions match act-rs (max abs err {err:.2e})")


if __name__ == "__main__":
    main()
