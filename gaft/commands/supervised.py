"""``gaft supervised``: a supervised PEFT baseline (docs/method.md §10), trained inside the repeated-LOSO protocol.

    gaft supervised --config configs/baselines/sup_lora_qkv_mlp.yaml --data.root HAZARD_DIR \\
        --backbone.weights dinov2_vits14_pretrain.pth --seed 3

The config holds the init arguments of :class:`gaft.pipelines.supervised.SupervisedBaseline` in the
``class_path``/``init_args`` style of the LightningCLI configs; several ``--config`` files merge in
order, any value can be overridden with a dotted flag (``--trainer.max_epochs 2``,
``--adapter.init_args.r 8``), and ``--print_config`` shows the merged result.
"""

from __future__ import annotations

HELP = "supervised PEFT baseline: adapter + head trained per LOSO split, evaluated by the Stage 2 protocol"


def add_arguments(parser) -> None:
    from gaft.pipelines.supervised import add_arguments as baseline_arguments

    baseline_arguments(parser)


def run(cfg) -> int:
    """Run one seed of a supervised baseline; prints the LOSO F2 and where the results are."""
    from gaft.pipelines.supervised import from_config

    baseline = from_config(cfg)
    summary = baseline.run()
    f2 = summary["metrics"]["f2"]
    sd = "" if f2["sd"] is None else f" ± {f2['sd']:.4f}"
    print(f"{baseline.method} seed {baseline.seed}: LOSO F2 {f2['mean']:.4f}{sd} over "
          f"{summary['repetitions_done']} repetitions; results in {baseline.out_dir}")
    return 0
