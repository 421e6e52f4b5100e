#!/usr/bin/env python3
"""Times torchvision's ResNet-18 trunk (conv1 to layer4, eval mode, fp32), the counterpart of
`cargo run -p act-model --example time_backbone -- H W`:

    ~/.cache/act-rs/lerobot-venv/bin/python tests/interop/time_torchvision_backbone.py 480 640 2
"""
import sys, time, torch, torchvision
torch.set_num_threads(int(sys.argv[3]) if len(sys.argv) > 3 else 2)
h, w = int(sys.argv[1]), int(sys.argv[2])
m = torchvision.models.resnet18()
trunk = torch.nn.Sequential(*list(m.children())[:-2]).eval()
x = torch.ones(1, 3, h, w)
with torch.inference_mode():
    for _ in range(3): trunk(x)
    t = []
    for _ in range(15):
        s = time.perf_counter(); trunk(x); t.append((time.perf_counter() - s) * 1e3)
t.sort(); print(f"torch {torch.__version__} resnet18 trunk {h}x{w}: median {t[7]:.1f} ms (threads {torch.get_num_threads()})")
