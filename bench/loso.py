"""Benchmark of the repeated-LOSO protocol on paper-sized random features (docs/method.md §9).

2,941 originals (124 positives: 67 log, 57 protrusion; 2,817 normals) + 20 variants per positive
(2,480), 384-d. Times the batched protocol (all probes of a chunk of repetitions in one
``fit_probes`` call) and the sequential oracle (one ``fit_probe`` per probe) in the same process.
The oracle is slow, so it runs ``--oracle-repetitions`` repetitions and is extrapolated linearly.

    python bench/loso.py [--repetitions 50] [--oracle-repetitions 2] [--threads 2]
"""

from __future__ import annotations

import argparse
import tempfile
import time

import torch

from gaft.evaluation.features import synthetic_feature_table
from gaft.evaluation.protocol import ProtocolConfig, run_protocol


def _time(table, repetitions: int, chunk: int, backend: str, device: str | None = None) -> tuple[float, dict]:
    with tempfile.TemporaryDirectory() as out:
        start = time.perf_counter()
        config = ProtocolConfig(repetitions=repetitions, chunk=chunk, backend=backend, device=device, progress=False,
                                tensorboard=False)
        summary = run_protocol(table, out, config)
        return time.perf_counter() - start, summary


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repetitions", type=int, default=50)
    parser.add_argument("--chunk", type=int, default=10, help="repetitions per batched fit_probes call")
    parser.add_argument("--oracle-repetitions", type=int, default=2)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--dim", type=int, default=384)
    parser.add_argument("--device", default=None, help="device of the batched probes (default: cpu)")
    parser.add_argument("--smoke", action="store_true", help="tiny sizes, seconds: checks the script runs (CI)")
    args = parser.parse_args()
    counts = None
    if args.smoke:
        # one thread: in the test suite other work shares the cores, and two spinning threads wait on each other
        args.repetitions, args.chunk, args.oracle_repetitions, args.dim, args.threads = 2, 2, 1, 8, 1
        counts = {"log": 6, "protrusion": 6}
    torch.set_num_threads(args.threads)
    sizes = {"positives": counts, "normals": 40, "variants": 2} if counts else {}
    table = synthetic_feature_table(**sizes, dim=args.dim, signal="none", seed=0)
    print(f"features: {len(table)} rows ({table.counts()}), {table.dim}-d; torch threads: {args.threads}")

    batched, summary = _time(table, args.repetitions, args.chunk, "batched", args.device)
    probes = args.repetitions * 2 * 6
    f2 = summary["metrics"]["f2"]
    print(
        f"batched ({args.device or 'cpu'}):  {args.repetitions} repetitions ({probes} probes) in {batched:.2f} s; "
        f"F2 {f2['mean']:.4f} ± {f2['sd']:.4f} (always-hazard {summary['references']['always_hazard_f2']:.4f})"
    )
    oracle_reps = min(args.oracle_repetitions, args.repetitions)
    oracle_part, _ = _time(table, oracle_reps, oracle_reps, "sequential")
    oracle = oracle_part * args.repetitions / oracle_reps
    print(
        f"oracle:   {oracle_reps} repetitions in {oracle_part:.2f} s, extrapolated to {args.repetitions}: "
        f"{oracle:.1f} s"
    )
    print(f"batched {batched:.2f} s vs oracle {oracle:.1f} s (extrapolated): {oracle / batched:.1f}x faster")


if __name__ == "__main__":
    main()
