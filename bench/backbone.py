"""Backbone throughput on the CPU: fused forward, forward with rollout, and a Stage-1-like training step.

    python bench/backbone.py [--iters 3] [--batch 16] [--backbone dinov2_vits14]

Prints images/s for (a) fused forward under no_grad, (b) forward returning attention plus rollout
under no_grad, (c) forward + backward through ``lora_qkv_mlp`` with rollout, the ratio of the time per
image of (b) to (a) (target <= 1.25), and last (d): the fused forward of the same backbone keeping a
release-size 37×37 position grid (resampled to the working grid once, then cached) against (a), whose
stored grid is the working one (target about 1: the cache makes the working size cost what it did), with
the cost of one cached lookup and of one uncached resample.
"""

from __future__ import annotations

import argparse
import warnings

import torch
from timing import median_times  # bench/timing.py


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--iters", type=int, default=3, help="timed iterations per case (median reported)")
    parser.add_argument("--warmup", type=int, default=1)
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--img-size", type=int, default=224)
    parser.add_argument("--backbone", default="dinov2_vits14")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)")
    parser.add_argument("--smoke", action="store_true", help="tiny sizes, seconds: checks the script runs (CI)")
    args = parser.parse_args()
    if args.smoke:
        args.backbone, args.img_size, args.batch, args.iters, args.warmup = "tiny", 42, 2, 1, 0

    from gaft.adapters import ADAPTERS
    from gaft.backbone import PRESETS, RandomInitWarning, VisionTransformer, attention_rollout, build_backbone

    if args.threads:
        torch.set_num_threads(args.threads)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RandomInitWarning)
        model = build_backbone(args.backbone, img_size=args.img_size).eval()
    x = torch.randn(args.batch, 3, args.img_size, args.img_size, generator=torch.Generator().manual_seed(0))
    grid, size = model.grid_size, (args.img_size, args.img_size)

    def fused() -> None:
        with torch.no_grad():
            model(x)

    def with_rollout() -> None:
        with torch.no_grad():
            out = model(x, return_attention=True)
            attention_rollout(out.attentions, out.num_prefix_tokens, grid, size)

    print(f"{args.backbone}, batch {args.batch}, {args.img_size} px, {torch.get_num_threads()} CPU threads, "
          f"median of {args.iters} after {args.warmup} warm-up")
    t_a, t_b = median_times([fused, with_rollout], args.iters, args.warmup)
    print(f"(a) fused forward, no_grad:            {args.batch / t_a:8.2f} images/s  ({t_a:.3f} s/batch)")
    print(f"(b) forward + rollout, no_grad:        {args.batch / t_b:8.2f} images/s  ({t_b:.3f} s/batch)")

    release_grid = VisionTransformer(**{**PRESETS[args.backbone], "img_size": args.img_size}, pos_embed_grid=(37, 37),
                                     pos_embed_interpolation="release").eval()
    release_grid.load_state_dict({**model.state_dict(), "pos_embed": torch.randn(1, 1 + 37 * 37, model.embed_dim)})

    def stored_37() -> None:
        with torch.no_grad():
            release_grid(x)

    t_a2, t_d = median_times([fused, stored_37], args.iters, args.warmup)

    adapter = ADAPTERS.build("lora_qkv_mlp").inject(model)
    target = torch.rand(args.batch, *size, generator=torch.Generator().manual_seed(1))

    def train_step() -> None:
        out = model(x, return_attention=True)
        _, R = attention_rollout(out.attentions, out.num_prefix_tokens, grid, size)
        ((R - target) ** 2).mean().backward()
        for param in adapter.parameters():
            param.grad = None

    (t_c,) = median_times([train_step], args.iters, args.warmup)
    print(f"(c) lora_qkv_mlp fwd+bwd with rollout: {args.batch / t_c:8.2f} images/s  ({t_c:.3f} s/batch)")
    print(f"ratio b/a (time per image): {t_b / t_a:.3f}  (target <= 1.25)")
    print(f"(d) fused forward, stored 37x37 grid:  {args.batch / t_d:8.2f} images/s  ({t_d:.3f} s/batch)")
    with torch.no_grad():
        lookup, resample = median_times([lambda: release_grid.pos_embed_for(*grid),
                                         lambda: release_grid._pos_cache.clear() or release_grid.pos_embed_for(*grid)],
                                        max(args.iters, 5) * 20, 1)
    print(f"ratio d/a (time per image, same run): {t_d / t_a2:.3f}  (target about 1; cached lookup "
          f"{lookup * 1e6:.1f} us, uncached resample {resample * 1e3:.2f} ms per forward)")


if __name__ == "__main__":
    main()
