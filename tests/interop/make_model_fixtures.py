#!/usr/bin/env python3
"""Records LeRobot's ACT on two small configs, for act-model's parity tests (no torch in CI).

    /tmp/lerobot-venv/bin/python tests/interop/make_model_fixtures.py

Both cases use dim 64, 2 heads, feed-forward 128, 2 encoder layers, 1 decoder layer, 2 VAE layers,
latent 8, chunk 10, state 14, environment state 7, action 14; `vision` adds two cameras (top,
wrist) at 64x80, `state` has none. tests/fixtures/act_<case>/ gets
- config.json: the ActConfig fields (LeRobot's names) and the features;
- model.safetensors: LeRobot's state dict (`model.*`). For `vision` the ResNet-18 backbone is left
  out to keep the fixture small: its tensors follow the closed-form `backbone_value` below, which
  the Rust test regenerates;
- io.safetensors: the batch, the VAE noise LeRobot drew (injected here through randn_like), and
  LeRobot's outputs: `infer.actions` (eval mode), `train.actions`, `train.mu`,
  `train.log_sigma_x2`, `train.l1`, `train.kld`, `train.loss` (train mode, dropout 0), and
  `grad.<param>` for a few named parameters.
"""

import json
import math
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import save_file

from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.policies.act.configuration_act import ACTConfig
from lerobot.policies.act.modeling_act import ACTPolicy

OUT = Path(__file__).resolve().parent.parent / "fixtures"
GRADS = [
    "model.action_head.weight",
    "model.encoder.layers.0.linear1.weight",
    "model.encoder.layers.0.self_attn.in_proj_weight",
    "model.decoder.layers.0.multihead_attn.out_proj.weight",
    "model.vae_encoder_latent_output_proj.weight",
    "model.encoder_latent_input_proj.bias",
    # The CVAE encoder's last layer computes the cls token's output only: its query, key and
    # value projections, feed-forward and norms all reach the loss through that token.
    "model.vae_encoder.layers.0.linear1.weight",
    "model.vae_encoder.layers.1.self_attn.in_proj_weight",
    "model.vae_encoder.layers.1.self_attn.out_proj.weight",
    "model.vae_encoder.layers.1.linear2.weight",
    "model.vae_encoder.layers.1.norm1.weight",
    "model.vae_encoder.layers.1.norm2.bias",
    "model.vae_encoder_cls_embed.weight",
    # The first decoder layer's self-attention projects its zero input once for the batch (the
    # positions reach the loss through its query and key; its out_proj has a zero gradient here,
    # as the value is the zero-initialised bias).
    "model.decoder.layers.0.self_attn.in_proj_bias",
    "model.decoder_pos_embed.weight",
]


def backbone_value(name: str, shape: tuple, k: int) -> np.ndarray:
    """Deterministic backbone tensors: k is the tensor's position among the sorted backbone names."""
    n = int(np.prod(shape))
    s = np.sin(0.7 * np.arange(n, dtype=np.float64) + 1.3 * k)
    if name.endswith("running_var"):
        v = 1.0 + 0.25 * (s + 1.0)
    elif name.endswith("running_mean") or name.endswith("bias"):
        v = 0.1 * s
    elif len(shape) == 1:  # batch-norm weight
        v = 1.0 + 0.1 * s
    else:  # convolution: uniform-like with Kaiming scale
        v = math.sqrt(3.0 / np.prod(shape[1:])) * s
    return v.reshape(shape).astype(np.float32)


def make(case: str) -> None:
    torch.manual_seed(0)
    cams = [] if case == "state" else ["observation.images.top", "observation.images.wrist"]
    inputs = {
        "observation.state": PolicyFeature(type=FeatureType.STATE, shape=(14,)),
        "observation.environment_state": PolicyFeature(type=FeatureType.ENV, shape=(7,)),
    }
    for cam in cams:
        inputs[cam] = PolicyFeature(type=FeatureType.VISUAL, shape=(3, 64, 80))
    outputs = {"action": PolicyFeature(type=FeatureType.ACTION, shape=(14,))}
    cfg = ACTConfig(
        input_features=inputs, output_features=outputs, chunk_size=10, n_action_steps=10, dim_model=64,
        n_heads=2, dim_feedforward=128, n_encoder_layers=2, n_decoder_layers=1, n_vae_encoder_layers=2,
        latent_dim=8, dropout=0.0, kl_weight=10.0, pretrained_backbone_weights=None, device="cpu",
    )
    policy = ACTPolicy(cfg)
    sd = policy.state_dict()
    if case == "vision":
        names = sorted(k for k in sd if k.startswith("model.backbone."))
        with torch.no_grad():
            for k, name in enumerate(names):
                sd[name].copy_(torch.from_numpy(backbone_value(name, tuple(sd[name].shape), k)))
    b = 3
    g = torch.Generator().manual_seed(1)
    batch = {
        "observation.state": torch.randn(b, 14, generator=g),
        "observation.environment_state": torch.randn(b, 7, generator=g),
        "action": torch.randn(b, cfg.chunk_size, 14, generator=g),
        "action_is_pad": torch.tensor([[False] * 10, [False] * 7 + [True] * 3, [False] + [True] * 9]),
    }
    for cam in cams:
        batch[cam] = torch.randn(b, 3, 64, 80, generator=g)
    io = {f"batch.{k}": v.clone() for k, v in batch.items()}

    policy.eval()
    with torch.no_grad():
        mb = dict(batch)
        if cams:
            mb["observation.images"] = [batch[c] for c in cams]
        io["infer.actions"] = policy.model(mb)[0]

    policy.train()
    noise = torch.randn(b, cfg.latent_dim, generator=g)
    io["noise"] = noise.clone()
    real = torch.randn_like
    torch.randn_like = lambda x, *a, **kw: noise.clone()
    try:
        mb = dict(batch)
        if cams:
            mb["observation.images"] = [batch[c] for c in cams]
        actions, (mu, log_sigma_x2) = policy.model(mb)
        loss, info = policy.forward(batch)
    finally:
        torch.randn_like = real
    loss.backward()
    io["train.actions"] = actions.detach()
    io["train.mu"] = mu.detach()
    io["train.log_sigma_x2"] = log_sigma_x2.detach()
    io["train.l1"] = torch.tensor([info["l1_loss"]])
    io["train.kld"] = torch.tensor([info["kld_loss"]])
    io["train.loss"] = loss.detach().reshape(1)
    params = dict(policy.named_parameters())
    for name in GRADS:
        io[f"grad.{name}"] = params[name].grad.detach().clone()

    d = OUT / f"act_{case}"
    d.mkdir(parents=True, exist_ok=True)
    weights = {k: v.detach().contiguous() for k, v in policy.state_dict().items()
               if not (case == "vision" and k.startswith("model.backbone."))}
    save_file(weights, str(d / "model.safetensors"))
    save_file({k: v.contiguous() for k, v in io.items()}, str(d / "io.safetensors"))
    config = {
        "chunk_size": cfg.chunk_size, "n_action_steps": cfg.n_action_steps, "dim_model": cfg.dim_model,
        "n_heads": cfg.n_heads, "dim_feedforward": cfg.dim_feedforward,
        "feedforward_activation": cfg.feedforward_activation, "n_encoder_layers": cfg.n_encoder_layers,
        "n_decoder_layers": cfg.n_decoder_layers, "use_vae": cfg.use_vae, "latent_dim": cfg.latent_dim,
        "n_vae_encoder_layers": cfg.n_vae_encoder_layers, "dropout": cfg.dropout, "kl_weight": cfg.kl_weight,
        "pre_norm": cfg.pre_norm,
        "features": {"state_dim": 14, "env_state_dim": 7, "cameras": cams, "action_dim": 14},
    }
    (d / "config.json").write_text(json.dumps(config, indent=2))
    if case == "state":
        save_original_act(policy.state_dict(), d / "original_act.ckpt")
    print(f"wrote {d}: {sum(v.numel() for v in weights.values())} weights saved, loss {loss.item():.6f}")


# LeRobot key prefix -> the original ACT repo's (REFERENCE.md's mapping, reversed).
TO_ORIGINAL = [
    ("model.vae_encoder_pos_enc", "model.pos_table"),
    ("model.vae_encoder_cls_embed.", "model.cls_embed."),
    ("model.vae_encoder_action_input_proj.", "model.encoder_action_proj."),
    ("model.vae_encoder_robot_state_input_proj.", "model.encoder_joint_proj."),
    ("model.vae_encoder_latent_output_proj.", "model.latent_proj."),
    ("model.vae_encoder.", "model.encoder."),
    ("model.encoder_latent_input_proj.", "model.latent_out_proj."),
    ("model.encoder_robot_state_input_proj.", "model.input_proj_robot_state."),
    ("model.encoder_img_feat_input_proj.", "model.input_proj."),
    ("model.encoder_1d_feature_pos_embed.", "model.additional_pos_embed."),
    ("model.decoder_pos_embed.", "model.query_embed."),
    ("model.backbone.", "model.backbones.0.0.body."),
    ("model.encoder.", "model.transformer.encoder."),
    ("model.decoder.", "model.transformer.decoder."),
]


def save_original_act(sd: dict, path: Path) -> None:
    """The same weights in the original repo's layout: renamed, with the six decoder layers it
    builds but never uses (tonyzhaozh/act#25) and its is_pad_head."""
    out = {}
    for k, v in sd.items():
        for a, b in TO_ORIGINAL:
            if k.startswith(a):
                k = b + k[len(a):]
                break
        out[k] = v.detach().clone()
    for k in [k for k in out if k.startswith("model.transformer.decoder.layers.0.")]:
        for i in range(1, 7):
            out[k.replace("layers.0.", f"layers.{i}.")] = out[k] * 0.5 + 0.1
    dim = sd["model.action_head.weight"].shape[1]
    out["model.is_pad_head.weight"] = torch.zeros(1, dim)
    out["model.is_pad_head.bias"] = torch.zeros(1)
    torch.save(out, path)


if __name__ == "__main__":
    make("state")
    make("vision")
