#!/usr/bin/env python3
"""Times torchvision's ResNet-18 trunk (conv1 to layer4, fp32), the counterpart of
`cargo run -p act-model --example time_backbone -- H W` (one image, eval mode) and, with
`--train B`, of `cargo run -p act-model --example time_backbone_train -- B H W` (B images,
FrozenBatchNorm2d as LeRobot's ACT builds it, forward then backward from the sum of layer4):

    ~/.cache/act-rs/lerobot-venv/bin/python tests/interop/time_torchvision_backbone.py 480 640 2
    ~/.cache/act-rs/lerobot-venv/bin/python tests/interop/time_torchvision_backbone.py 96 128 2 --train 8
"""
import argparse, statistics, time, torch, torchvision
from torchvision.ops.misc import FrozenBatchNorm2d

ap = argparse.ArgumentParser()
ap.add_argument("h", type=int)
ap.add_argument("w", type=int)
ap.add_argument("threads", type=int, nargs="?", default=2)
ap.add_argument("--train", type=int, metavar="B", help="time forward + backward at batch B")
a = ap.parse_args()
torch.set_num_threads(a.threads)
if a.train is None:
    m = torchvision.models.resnet18()
    trunk = torch.nn.Sequential(*list(m.children())[:-2]).eval()
    x = torch.ones(1, 3, a.h, a.w)
    with torch.inference_mode():
        for _ in range(3): trunk(x)
        t = []
        for _ in range(15):
            s = time.perf_counter(); trunk(x); t.append((time.perf_counter() - s) * 1e3)
    t.sort(); print(f"torch {torch.__version__} resnet18 trunk {a.h}x{a.w}: median {t[7]:.1f} ms (threads {torch.get_num_threads()})")
else:
    m = torchvision.models.resnet18(norm_layer=FrozenBatchNorm2d)
    trunk = torch.nn.Sequential(*list(m.children())[:-2])
    x = torch.ones(a.train, 3, a.h, a.w)
    fwd, bwd = [], []
    for _ in range(6):
        s = time.perf_counter(); y = trunk(x).sum(); fwd.append((time.perf_counter() - s) * 1e3)
        s = time.perf_counter(); y.backward(); bwd.append((time.perf_counter() - s) * 1e3)
    med = lambda v: statistics.median(v[1:])
    print(f"torch {torch.__version__} resnet18 trunk {a.train}x3x{a.h}x{a.w}: forward {med(fwd):.1f} ms, backward {med(bwd):.1f} ms (medians of 5, threads {torch.get_num_threads()})")
