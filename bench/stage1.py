"""Stage 1 training-step cost: the GAFT step against a frozen forward plus a plain training step.

    python bench/stage1.py [--device cpu|cuda] [--batch 8] [--iters 3] [--config configs/gaft/qkv_mlp.yaml]

Cases, on one ``GeoAnchoredAdaptation`` built from the config's model section (ViT-S/14 at 224 px,
``lora_qkv_mlp`` by default; random weights, which time like DINOv2's):

- ``gaft``: the real step: frozen pass (adapters off, no_grad, fused attention) + adapted pass with
  attention + rollout + L_geo + β·L_KL, backward, AdamW;
- ``frozen``: the frozen no-grad forward alone;
- ``plain``: forward/backward of the same adapted model without rollout (fused attention, a loss on
  the CLS token), AdamW.

Prints seconds per step (median), peak memory, that the backbone's parameters are held once, and
last the ratio gaft / (frozen + plain) (target <= 1.3). On CUDA it runs under bf16 autocast
(the configs' bf16-mixed) and also prints images/s.
"""

from __future__ import annotations

import argparse
import gc
import resource
import sys
import warnings
from pathlib import Path

import torch
import torch.nn.functional as F
import yaml
from timing import median_times  # bench/timing.py

REPO = Path(__file__).resolve().parents[1]


def build_module(config_path: Path, backbone: str | None, adapter_name: str | None):
    from gaft.adapters import ADAPTERS
    from gaft.adapters.base import Adapter
    from gaft.backbone import BackboneConfig, RandomInitWarning
    from gaft.modules import GeoAnchoredAdaptation
    from gaft.registry import import_object

    args = dict(yaml.safe_load(config_path.read_text())["model"]["init_args"])
    spec = args.pop("adapter")
    adapter: Adapter = (ADAPTERS.build(adapter_name, **{k: v for k, v in spec.get("init_args", {}).items()
                                                         if k != "targets"}) if adapter_name
                        else import_object(spec["class_path"])(**spec.get("init_args", {})))
    backbone_args = dict(args.pop("backbone"))
    backbone_args["weights"] = None  # timing only: random values cost the same
    if backbone:
        backbone_args["name"] = backbone
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RandomInitWarning)
        return GeoAnchoredAdaptation(BackboneConfig(**backbone_args), adapter, **args)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu", choices=("cpu", "cuda"))
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--iters", type=int, default=3, help="timed iterations per case (median reported)")
    parser.add_argument("--warmup", type=int, default=1)
    parser.add_argument("--config", type=Path, default=REPO / "configs" / "gaft" / "qkv_mlp.yaml")
    parser.add_argument("--backbone", default=None, help="override the config's backbone preset")
    parser.add_argument("--adapter", default=None, help="registered adapter name overriding the config's")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)")
    parser.add_argument("--smoke", action="store_true", help="tiny sizes, seconds: checks the script runs (CI)")
    args = parser.parse_args()

    from gaft.backbone import VisionTransformer

    if args.device == "cuda" and not torch.cuda.is_available():
        print("bench/stage1.py: --device cuda but no CUDA device is available", file=sys.stderr)
        return 2
    if args.smoke:
        args.config, args.batch, args.iters, args.warmup = REPO / "configs" / "gaft" / "demo.yaml", 2, 1, 0
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    torch.manual_seed(0)
    module = build_module(args.config, args.backbone, args.adapter).to(device)
    backbone, adapter = module.backbone, module.adapter
    size = backbone.img_size
    optimizer = torch.optim.AdamW(adapter.parameters(), lr=module.lr, weight_decay=module.weight_decay)

    gen = torch.Generator().manual_seed(0)
    coarse = torch.rand(args.batch, 1, 8, 8, generator=gen)
    batch = {
        "image": torch.randn(args.batch, 3, size, size, generator=gen).to(device),
        "prior": F.interpolate(coarse, size=(size, size), mode="bilinear")[:, 0].to(device),  # smooth M*-like maps
        "valid": torch.ones(args.batch, size, size, device=device),
        "ok": torch.ones(args.batch, dtype=torch.bool, device=device),
        "has_image": torch.ones(args.batch, dtype=torch.bool, device=device),
    }
    target = torch.zeros(args.batch, backbone.embed_dim, device=device)
    cuda = device.type == "cuda"
    autocast = torch.autocast("cuda", dtype=torch.bfloat16) if cuda else torch.autocast("cpu", enabled=False)
    sync = torch.cuda.synchronize if cuda else (lambda: None)
    peaks: dict[str, float] = {}

    def measured(name, fn):
        def step():
            if cuda:
                torch.cuda.reset_peak_memory_stats()
            with autocast:
                fn()
            if cuda:
                peaks[name] = max(peaks.get(name, 0.0), torch.cuda.max_memory_allocated() / 2**20)
        return step

    def gaft_step():
        optimizer.zero_grad(set_to_none=True)
        module.compute_losses(batch)["loss"].backward()
        optimizer.step()

    def frozen_forward():
        with torch.no_grad(), adapter.disabled():
            backbone(batch["image"])

    def plain_step():
        optimizer.zero_grad(set_to_none=True)
        F.mse_loss(backbone(batch["image"]).cls.float(), target).backward()
        optimizer.step()

    names = ("gaft", "frozen", "plain")
    times = median_times([measured(n, f) for n, f in zip(names, (gaft_step, frozen_forward, plain_step))],
                          args.iters, args.warmup, sync)

    name = module.hparams["adapter"].get("name") or module.hparams["adapter"].get("class_path")
    where = torch.cuda.get_device_name() if cuda else f"CPU, {torch.get_num_threads()} torch threads"
    print(f"Stage 1 step, {module.backbone_config.name} at {size} px, {name}, batch {args.batch}, {where}"
          f"{', bf16 autocast' if cuda else ', fp32'}")
    for case, seconds in zip(names, times):
        line = f"  {case:<7} {seconds:8.3f} s/step"
        if cuda:
            line += f"  {args.batch / seconds:8.1f} images/s  peak {peaks[case]:8.1f} MiB"
        print(line)

    # the frozen reference is the same module: one ViT, each parameter tensor stored once
    gc.collect()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # isinstance on some deprecated torch objects warns
        vits = sum(isinstance(obj, VisionTransformer) for obj in gc.get_objects())
    params = list(module.parameters())
    storages = {p.untyped_storage().data_ptr() for p in params}
    frozen = sum(p.numel() for p in params if not p.requires_grad)
    trainable = sum(p.numel() for p in params if p.requires_grad)
    print(f"  backbone held once: {vits} VisionTransformer in memory; {len(params)} parameter tensors in "
          f"{len(storages)} storages; {frozen:,} frozen + {trainable:,} adapter values "
          f"(adapter reports {adapter.num_parameters():,})")
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB on Linux
    if cuda:
        print(f"  peak GPU memory {max(peaks.values()):.1f} MiB (gaft step {peaks['gaft']:.1f}); peak host RSS "
              f"{rss:.0f} MiB")
    else:
        print(f"  peak memory (process RSS) {rss:.0f} MiB")
    ratio = times[0] / (times[1] + times[2])
    print(f"ratio gaft / (frozen + plain) = {ratio:.3f} (target <= 1.3)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
