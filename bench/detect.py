"""Detector throughput: bare backbone vs the exported bundle (eager, rollout included) vs fp32 and int8 ONNX.

    python bench/detect.py [--batch 1 8] [--iters 5] [--threads N] [--device cuda] [--exporter torchscript] [--smoke]

A bundle of a random ViT-S/14 with a random, non-zero ``lora_qkv_mlp`` adapter (merged at export) and a
random probe is exported through ``gaft export``'s pipeline into a temporary folder, then for each batch
size, on uint8 camera frames (480×640, bottom-centre crop 448 → 224 px):

- (a) the bare backbone's fused forward (SDPA, no attention kept) on already normalised 224 px images;
- (b) the bundle in eager mode, ``HazardDetector(frames)``: OpenCV crop and resize, normalisation, the
  forward with attention, the CLS rollout, pooling, probe;
- (c) the ONNX bundle in ONNX Runtime (``detector.onnx``: the same, preprocessing inside the graph),
  with as many intra-op threads as torch uses;
- (d) ``gaft detect`` on an image folder of these frames as PNGs (decode and CSV included, no overlays;
  :func:`bench_detect_folder`);
- (e) the int8 graph (``detector.int8.onnx``: ONNX Runtime dynamic quantization of MatMul/Gemm, as
  ``gaft export --quantize int8`` writes it) in ONNX Runtime, with its max |Δlogit| against the fp32 graph
  and the share of frames whose decision at the bundle's threshold differs, on the bench frames.

Images/s per case and the model sizes; the ratios of time per image (b/a, c/b, d/b, and the int8 speed-up
c/e) are printed last. Targets: b/a ≤ 1.2, c/b ≤ 1.0, rate(d) ≥ 0.85 × rate(b), int8 ≥ 1.3 × fp32 at batch 1.
``--device cuda`` adds (a) and (b) on the GPU. ``--smoke`` runs the tiny backbone on a few small frames in
seconds (for CI).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
import torch
from timing import median_times  # bench/timing.py


def import_seconds(module: str) -> float:
    """Seconds ``import module`` takes in a fresh interpreter."""
    code = f"import time; t = time.perf_counter(); import {module}; print(time.perf_counter() - t)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return float(out.stdout.strip().splitlines()[-1])


def make_bundle(folder: Path, backbone_name: str, img_size: int, input_size: tuple[int, int], onnx: bool,
                exporter: str = "torchscript") -> Path:
    """A bundle of a random backbone + random LoRA (merged) + random probe, through the export pipeline.

    With ``onnx`` also ``detector.onnx`` and ``detector.int8.onnx`` (the fp32 graph quantised as ``gaft export
    --quantize int8`` does; the export gate needs a hazard set, so the bench measures its own agreement).
    """
    from gaft.adapters import ADAPTERS
    from gaft.adapters.io import backbone_record, save_adapter
    from gaft.backbone import BackboneConfig
    from gaft.deploy.provenance import adapter_provenance, now
    from gaft.evaluation.deploy_probe import DeployableProbe, save_probe
    from gaft.pipelines.export import export_detector
    from gaft.pipelines.onnx_export import quantize_int8

    backbone = BackboneConfig(name=backbone_name, img_size=img_size)
    adapter = ADAPTERS.build("lora_qkv_mlp").inject(backbone.build())
    with torch.no_grad(), torch.random.fork_rng():
        torch.manual_seed(1)
        for _, param in adapter.named_parameters():
            param.normal_(0.0, 0.02)
    adapter_file = save_adapter(folder / "adapter.safetensors", adapter, backbone)
    dim = adapter.backbone.embed_dim
    record = {"format": "gaft-probe", "version": 1, "method": "bench", "pooling": "rollout", "dim": dim,
              "threshold": 0.0, "threshold_by": "cv", "estimate": {}, "preprocess": {"size": img_size, "crop": 448},
              "provenance": {"backbone": backbone_record(backbone), "adapter": adapter_provenance(adapter_file),
                             "hazard": None, "gaft_version": "bench", "date": now()}}
    rng = np.random.default_rng(0)
    probe = DeployableProbe(weight=rng.normal(0, 0.1, dim).astype(np.float32), bias=0.0, threshold=0.0,
                            threshold_by="cv", estimate={})
    save_probe(folder / "probe", probe, record)
    out = folder / "detector"
    export_detector(out, backbone, folder / "probe", adapter_file, format="onnx" if onnx else "bundle",
                    input_size=input_size, exporter=exporter)
    if onnx:
        quantize_int8(out / "detector.onnx", out / "detector.int8.onnx", {})
    return out


def bench_detect_folder(bundle: Path, frames: np.ndarray, batch: int, iters: int) -> float | None:
    """(d) ``gaft detect`` on a folder of these frames (PNG decode and CSV included, no overlays): images/s.

    The folder holds ``max(4 × batch, 16)`` PNGs (the frames, each repeat shifted by a few pixels) so that
    a run is several batches long, as on a recording; the detect pipeline (:func:`gaft.deploy.detect.detect`,
    ``batch_size=batch``, no progress bar) runs on it ``iters`` times after one warm-up run, with the
    bundle loaded as ``gaft detect`` loads it; frames / median seconds of a run. Each run alternates with
    the detector's direct call on the same frames decoded in memory (case (b) over the whole folder), and
    that pair's ratio is printed too: on a machine shared with other work it is the steadier figure.
    """
    import cv2

    from gaft.deploy import HazardDetector
    from gaft.deploy.detect import DetectConfig, detect

    with tempfile.TemporaryDirectory() as tmp:
        folder, out = Path(tmp) / "frames", Path(tmp) / "out"
        folder.mkdir()
        count = max(4 * batch, 16)
        for i in range(count):
            frame = np.roll(frames[i % len(frames)], shift=i // len(frames), axis=1)
            cv2.imwrite(str(folder / f"frame{i:05d}.png"), cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
        decoded = [cv2.cvtColor(cv2.imread(str(p)), cv2.COLOR_BGR2RGB) for p in sorted(folder.iterdir())]
        detector = HazardDetector.load(bundle)
        config = DetectConfig(batch_size=batch, progress=False)

        def direct() -> None:
            for i in range(0, count, batch):
                detector(decoded[i : i + batch])

        seconds, direct_seconds = median_times([lambda: detect(detector, folder, out, config), direct], iters, warmup=1)
    print(f"batch {batch}: (d) gaft detect on a folder of {count} PNGs {count / seconds:7.2f} img/s, alternating "
          f"with (b) on the same frames {count / direct_seconds:7.2f} img/s: rate ratio "
          f"{direct_seconds / seconds:.3f} (target >= 0.85)")
    return count / seconds


def cpu_cases(backbone, detector, session, frames: np.ndarray, iters: int, warmup: int, int8=None) -> list[float]:
    """Images/s of (a), (b) and, with sessions, (c) fp32 ONNX and (e) int8 ONNX on one batch of uint8 frames."""
    images = detector.preprocess(frames)

    def bare() -> None:
        with torch.no_grad():
            backbone(images)

    def eager() -> None:
        detector(frames)

    def runtime() -> None:
        session.run(None, {"rgb": frames})

    def quantised() -> None:
        int8.run(None, {"rgb": frames})

    steps = [bare, eager] + ([runtime] if session is not None else []) + ([quantised] if int8 is not None else [])
    return [len(frames) / t for t in median_times(steps, iters, warmup)]


def int8_agreement(session, int8, frames: np.ndarray, threshold: float) -> tuple[float, float]:
    """(max |Δlogit|, share of differing decisions) of the int8 graph against the fp32 one on ``frames``."""
    fp32 = session.run(["logit"], {"rgb": frames})[0]
    quant = int8.run(["logit"], {"rgb": frames})[0]
    return float(np.abs(fp32 - quant).max()), float(np.mean((fp32 >= threshold) != (quant >= threshold)))


def gpu_cases(backbone, detector, frames: np.ndarray, iters: int, warmup: int) -> list[float]:
    """Images/s of (a) and (b) on the GPU (the detector's device)."""
    images = detector.preprocess(frames)

    def bare() -> None:
        with torch.no_grad():
            backbone(images)
        torch.cuda.synchronize()

    def eager() -> None:
        detector(frames)  # copies the answer to the host, which synchronises

    return [len(frames) / t for t in median_times([bare, eager], iters, warmup)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, nargs="+", default=[1, 8], help="batch sizes")
    parser.add_argument("--iters", type=int, default=5, help="timed iterations per case (median reported)")
    parser.add_argument("--warmup", type=int, default=1)
    parser.add_argument("--threads", type=int, default=None, help="torch (and ONNX Runtime) CPU threads")
    parser.add_argument("--device", default="cpu", help="cuda adds (a) and (b) on the GPU")
    parser.add_argument("--exporter", default="torchscript", help="ONNX exporter: torchscript, dynamo or auto")
    parser.add_argument("--smoke", action="store_true", help="tiny backbone, small frames, one iteration")
    args = parser.parse_args()

    if args.smoke and args.threads is None:
        args.threads = 1  # tiny tensors: a second thread only waits on the first
    if args.threads:
        torch.set_num_threads(args.threads)
    name, img_size, frame_shape = ("dinov2_vits14", 224, (480, 640))
    if args.smoke:
        name, img_size, frame_shape = "tiny", 56, (64, 80)
        args.batch, args.iters, args.warmup = [1, 2], 1, 1
    try:
        import onnx  # noqa: F401  (the exporter needs it)
        import onnxruntime as ort
    except ImportError:
        ort = None
        print("onnx / onnxruntime missing (optional extra 'deploy'): case (c) is skipped")

    if not args.smoke:
        print(f"import gaft.deploy: {import_seconds('gaft.deploy'):.2f} s; import lightning: "
              f"{import_seconds('lightning'):.2f} s (each in a fresh interpreter)")
    from gaft.backbone import RandomInitWarning, build_backbone
    from gaft.deploy import HazardDetector

    with tempfile.TemporaryDirectory() as tmp, warnings.catch_warnings():
        warnings.simplefilter("ignore", RandomInitWarning)
        start = time.perf_counter()
        bundle = make_bundle(Path(tmp), name, img_size, frame_shape, onnx=ort is not None, exporter=args.exporter)
        print(f"bundle exported in {time.perf_counter() - start:.1f} s ({name}, random weights, lora_qkv_mlp merged)")
        sizes = {p.name: p.stat().st_size / 2**20 for p in sorted(bundle.iterdir()) if p.suffix != ".json"}
        print("model size: " + ", ".join(f"{k} {v:.2f} MiB" for k, v in sizes.items()))
        backbone = build_backbone(name, img_size=img_size).eval()
        detector = HazardDetector.load(bundle)
        session = int8 = None
        if ort is not None:
            options = ort.SessionOptions()
            options.intra_op_num_threads = torch.get_num_threads()
            session = ort.InferenceSession(str(bundle / "detector.onnx"), options, providers=["CPUExecutionProvider"])
            int8 = ort.InferenceSession(str(bundle / "detector.int8.onnx"), options,
                                        providers=["CPUExecutionProvider"])
        rng = np.random.default_rng(0)
        print(f"{name}, {img_size} px from {frame_shape[0]}x{frame_shape[1]} uint8 frames, "
              f"{torch.get_num_threads()} CPU threads, median of {args.iters} after {args.warmup} warm-up")
        rates: dict[tuple[str, int], float] = {}
        for batch in args.batch:
            frames = rng.integers(0, 256, size=(batch, *frame_shape, 3), dtype=np.uint8)
            cases = "abc" + ("e" if int8 is not None else "")
            for case, rate in zip(cases, cpu_cases(backbone, detector, session, frames, args.iters, args.warmup,
                                                   int8)):
                rates[(case, batch)] = rate
            if int8 is not None:
                delta, changed = int8_agreement(session, int8, frames, detector.threshold)
                print(f"batch {batch}: (e) int8 {rates[('e', batch)]:7.2f} img/s, max |Δlogit| vs fp32 {delta:.3g}, "
                      f"{changed:.0%} of decisions differ")
            folder_rate = bench_detect_folder(bundle, frames, batch, args.iters)
            if folder_rate is not None:
                rates[("d", batch)] = folder_rate
            print(f"batch {batch}: (a) bare backbone {rates[('a', batch)]:7.2f} img/s   "
                  f"(b) bundle eager {rates[('b', batch)]:7.2f} img/s   "
                  + (f"(c) ONNX Runtime {rates[('c', batch)]:7.2f} img/s" if ("c", batch) in rates else "(c) skipped")
                  + (f"   (d) gaft detect {rates[('d', batch)]:7.2f} img/s" if ("d", batch) in rates else ""))
        if args.device.startswith("cuda"):
            if not torch.cuda.is_available():
                print(f"--device {args.device}: no GPU here; skipped")
            else:
                gpu_backbone = backbone.to(args.device)
                gpu_detector = HazardDetector.load(bundle, device=args.device)
                for batch in args.batch:
                    frames = rng.integers(0, 256, size=(batch, *frame_shape, 3), dtype=np.uint8)
                    a, b = gpu_cases(gpu_backbone, gpu_detector, frames, max(args.iters, 10), max(args.warmup, 3))
                    print(f"{torch.cuda.get_device_name()} batch {batch}: (a) bare backbone {a:8.1f} img/s   "
                          f"(b) bundle eager {b:8.1f} img/s   b/a {a / b:.2f}")
        # the ratios of time per image, last (targets: b/a <= 1.2, c/b <= 1.0, d/b <= 1 / 0.85)
        for batch in args.batch:
            line = f"batch {batch}: b/a = {rates[('a', batch)] / rates[('b', batch)]:.2f}"
            if ("c", batch) in rates:
                line += f"   c/b = {rates[('b', batch)] / rates[('c', batch)]:.2f}"
            if ("d", batch) in rates:
                line += f"   d/b = {rates[('b', batch)] / rates[('d', batch)]:.2f}"
            if ("e", batch) in rates:
                line += f"   int8 speed-up c/e = {rates[('e', batch)] / rates[('c', batch)]:.2f} (target >= 1.3)"
            print(line)


if __name__ == "__main__":
    main()
