"""Backbone time per clip and feature-cache size per clip.

Run by hand and record the figures in benchmarks/RESULTS.md:

    python benchmarks/bench_backbones.py            # conv default and a tiny V-JEPA2, CPU
    python benchmarks/bench_backbones.py --vitl     # also ViT-L (random weights: same cost), slow on CPU
    python benchmarks/bench_backbones.py --vitl --device cuda

One clip = K = 16 frames at 256×256, the window of one frame. Medians over ``--repeats`` runs.
ViT-L is built from transformers' default VJEPA2Config (the architecture of
facebook/vjepa2-vitl-fpc64-256) with random weights: timing does not depend on the weights, and
no download is needed.
"""

from __future__ import annotations

import argparse

import torch
from timing import median_seconds  # benchmarks/timing.py (the script's folder is on sys.path)

from torchrl_riskworld.cli import CommandParser, add_verbose_flag
from torchrl_riskworld.data.features import cache_size_per_clip
from torchrl_riskworld.modules.visual import ConvBackbone, VJEPA2Backbone, extract_features


def _vjepa2(device: str, **config):
    from transformers import VJEPA2Config, VJEPA2Model

    return VJEPA2Backbone(VJEPA2Model(VJEPA2Config(**config))).to(device)


def main() -> None:
    parser = CommandParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--device", default="cpu")
    parser.add_argument(
        "--vitl", action="store_true", help="also time ViT-L (about 35 s per clip on 2 CPU cores)"
    )
    add_verbose_flag(parser)
    args = parser.parse_args()
    print(f"# torch {torch.__version__}, {torch.get_num_threads()} threads, device {args.device}")
    video = torch.randint(0, 256, (1, 16, 3, 256, 256), dtype=torch.uint8, device=args.device)
    boxes = torch.tensor([[[100.0, 100.0, 120.0, 140.0]] * 20], device=args.device)
    backbones = {"conv (default, D 256)": ConvBackbone().eval().to(args.device)}
    try:
        backbones["tiny V-JEPA2 (D 32, 2 layers)"] = _vjepa2(
            args.device,
            hidden_size=32,
            num_hidden_layers=2,
            num_attention_heads=2,
            crop_size=256,
            pred_hidden_size=32,
            pred_num_hidden_layers=1,
            pred_num_attention_heads=2,
        )
        if args.vitl:
            backbones["V-JEPA2 ViT-L (D 1024, 24 layers)"] = _vjepa2(args.device)
    except ImportError:
        print("transformers is not installed: V-JEPA2 skipped (pip install 'torchrl_riskworld[vision]')")
    for name, backbone in backbones.items():
        with torch.no_grad():
            seconds = median_seconds(
                lambda b=backbone: extract_features(b, video, boxes), 1 if "ViT-L" in name else args.repeats
            )
        dim = backbone.feature_dim
        size = cache_size_per_clip(160, 20, dim, fp16=True)
        print(
            f"{name}: {seconds:.3f} s per clip window; cache per 8 s clip (T 160, 20 actors, fp16): "
            f"{size / 2**20:.2f} MiB"
        )


if __name__ == "__main__":
    main()
