"""Pretraining step cost, and the stand-in's detector latency beside ViT-S/14's.

    python bench/pretrain.py [--batch 32] [--iters 5] [--size 112] [--smoke]

Cases, in one process, alternating (bench/timing.py):

- ``pretrain``: the real step of :class:`gaft.modules.pretrain.BackbonePretraining` (``compact_xs14``,
  geometry objective): augmentation, forward, geometry head and loss, backward, AdamW;
- ``plain``: forward/backward of the same ViT with a loss on its patch tokens, AdamW.

Prints seconds per step (median), images/s, and the ratio pretrain / plain (target <= 1.3). Then the
detector's network at batch 1 — forward with attention, rollout, rollout pooling (what ``HazardDetector``
runs before its affine probe) — for the stand-in at ``--size`` and for ViT-S/14 at 224 px, in ms per frame.
"""

from __future__ import annotations

import argparse
import sys
import warnings

import torch
from timing import median_times  # bench/timing.py


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--iters", type=int, default=5)
    parser.add_argument("--size", type=int, default=112)
    parser.add_argument("--smoke", action="store_true", help="a few seconds: batch 4, 28 px, 1 iteration")
    args = parser.parse_args()
    if args.smoke:
        args.batch, args.iters, args.size = 4, 1, 28

    from gaft.backbone import BackboneConfig, RandomInitWarning
    from gaft.modules.pretrain import BackbonePretraining, augment, normalise

    warnings.simplefilter("ignore", RandomInitWarning)
    torch.manual_seed(0)
    model = BackbonePretraining(BackboneConfig("compact_xs14", img_size=args.size))
    grid = args.size // 14
    images = torch.randint(0, 256, (args.batch, args.size, args.size, 3), dtype=torch.uint8)
    targets, masks = torch.randn(args.batch, 5, grid, grid), torch.ones(args.batch, 3, grid, grid)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    step_index = [0]

    def pretrain_step() -> None:
        g = torch.Generator().manual_seed(step_index[0])
        step_index[0] += 1
        x, t, m = augment(images, targets, masks, g, True, 0.2)
        loss = model.losses(x, t, m)["loss"]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    def plain_step() -> None:
        x = normalise(images.permute(0, 3, 1, 2).float() / 255.0)
        loss = model.backbone(x).patches.pow(2).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    warmup = 0 if args.smoke else 1
    t_pre, t_plain = median_times([pretrain_step, plain_step], args.iters, warmup)
    print(f"threads {torch.get_num_threads()}, compact_xs14 at {args.size} px, batch {args.batch}")
    print(f"pretrain step {t_pre:.4f} s ({args.batch / t_pre:.1f} img/s); plain forward/backward {t_plain:.4f} s "
          f"({args.batch / t_plain:.1f} img/s)")
    ratio = t_pre / t_plain
    print(f"ratio pretrain / plain: {ratio:.2f} (target <= 1.3)")
    detector_latency(args)
    return 0


def detector_latency(args) -> None:
    """ms per frame at batch 1 of forward-with-attention + rollout + rollout pooling, stand-in and ViT-S/14."""
    from gaft.backbone import BackboneConfig
    from gaft.modules.extractor import PooledFeatures

    cases = [("compact_xs14", args.size), ("dinov2_vits14", 28 if args.smoke else 224)]
    nets = [PooledFeatures(BackboneConfig(name, img_size=size), pooling=["rollout"]) for name, size in cases]
    frames = [torch.randn(1, 3, size, size) for _, size in cases]
    steps = [lambda n=n, x=x: n(x) for n, x in zip(nets, frames)]
    times = median_times(steps, max(3, args.iters * 4) if not args.smoke else 1, 0 if args.smoke else 2)
    shown = ", ".join(f"{name} at {size} px {1000 * t:.1f} ms" for (name, size), t in zip(cases, times))
    print(f"detector network, batch 1: {shown}; ViT-S/14 / stand-in {times[1] / times[0]:.1f}x")


if __name__ == "__main__":
    sys.exit(main())
