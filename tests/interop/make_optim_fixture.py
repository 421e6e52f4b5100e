#!/usr/bin/env python3
"""Records LeRobot's optimizer step for act-train's AdamW test (no torch in CI).

    ~/.cache/act-rs/lerobot-venv/bin/python tests/interop/make_optim_fixture.py

tests/fixtures/adamw.safetensors: two parameters, `backbone.weight` [4, 3] and `head.weight` [5],
in LeRobot's two groups (the backbone at lr_backbone), stepped 6 times by the optimizer LeRobot's
ACT preset builds (lerobot.optim.optimizers.AdamWConfig: torch.optim.AdamW, eps 1e-8), each step
after torch's clip_grad_norm_ with max_norm 1.0 on the given gradients, as lerobot_train does.
`p0.*` the start, `grad.<t>.*` the gradients fed at step t, `p.<t>.*` the parameters after it,
`norm` the total norms clip_grad_norm_ returned.
"""

from pathlib import Path

import torch
from safetensors.torch import save_file

from lerobot.optim.optimizers import AdamWConfig

OUT = Path(__file__).resolve().parent.parent / "fixtures" / "adamw.safetensors"
LR, LR_BACKBONE, WD, CLIP = 1e-2, 3e-3, 1e-2, 1.0

torch.manual_seed(0)
backbone = torch.nn.Parameter(torch.randn(4, 3))
head = torch.nn.Parameter(torch.randn(5))
cfg = AdamWConfig(lr=LR, weight_decay=WD, grad_clip_norm=CLIP)
opt = cfg.build([{"params": [head]}, {"params": [backbone], "lr": LR_BACKBONE}])
out = {"p0.backbone.weight": backbone.detach().clone(), "p0.head.weight": head.detach().clone()}
norms = []
for t in range(6):
    # Some steps well above the clip norm, some below.
    scale = 2.0 if t % 2 == 0 else 0.05
    gb, gh = torch.randn(4, 3) * scale, torch.randn(5) * scale
    out[f"grad.{t}.backbone.weight"], out[f"grad.{t}.head.weight"] = gb.clone(), gh.clone()
    backbone.grad, head.grad = gb, gh
    norms.append(float(torch.nn.utils.clip_grad_norm_([backbone, head], CLIP)))
    opt.step()
    opt.zero_grad()
    out[f"p.{t}.backbone.weight"] = backbone.detach().clone()
    out[f"p.{t}.head.weight"] = head.detach().clone()
out["norm"] = torch.tensor(norms)
out["hyper"] = torch.tensor([LR, LR_BACKBONE, WD, CLIP])
save_file({k: v.contiguous().float() for k, v in out.items()}, OUT)
print(f"wrote {OUT}: norms {norms}")
