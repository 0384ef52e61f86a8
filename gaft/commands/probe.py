"""The deployable probe: one probe on a whole hazard set, with the threshold a robot alarms at.

    gaft probe fit --config configs/probe/gaft.yaml --data.root HAZARD_DIR \\
        --model.backbone.weights dinov2_vits14_pretrain.pth --model.method gaft_qkv_mlp \\
        --model.adapter runs/gaft_qkv_mlp/version_0/checkpoints/best.adapter.safetensors \\
        --threshold_by loso --out runs/deploy/probe

The config is a probe config of ``gaft test`` (``model``: the feature extractor with backbone, adapter, pooling
and protocol settings; ``data``: the hazard set; ``trainer``: the Lightning Trainer of the feature
extraction), unchanged; features come from the same cache. One probe is trained on every row (all scenarios'
positives with their variants, all normals) with the protocol's probe settings; its threshold is F2-optimal
on held-out scores: ``--threshold_by loso`` (default) scores each scenario with a probe that never saw it, the
honest threshold for an unseen morphology; ``cv`` uses grouped stratified folds as inside the protocol.
Writes ``OUT/probe.safetensors``, ``OUT/probe.json`` and ``OUT/features_<pooling>.npz``; ``gaft export`` reads them.
"""

from __future__ import annotations

from typing import Any, Literal

from gaft.commands import Verb

HELP = "the deployable probe: fit one probe on a whole hazard set and choose its threshold (gaft probe fit)"
FIT_HELP = "fit the deployable probe of one backbone (+ adapter) on a hazard set; writes probe.safetensors + .json"


def add_fit_arguments(parser) -> None:
    from gaft.data.hazard_datamodule import HazardDataModule
    from gaft.evaluation.deploy_probe import THRESHOLD_RULES
    from gaft.modules.extractor import HazardFeatureExtractor

    parser.add_subclass_arguments(HazardFeatureExtractor, "model", required=True,
                                  help="the feature extractor of a probe config (backbone, adapter, pooling, protocol)")
    parser.add_subclass_arguments(HazardDataModule, "data", required=True, help="the hazard set")
    parser.add_argument("--trainer", type=dict[str, Any], default={},
                        help="Lightning Trainer arguments of the feature extraction (accelerator, devices, ...)")
    parser.add_argument("--seed_everything", type=int | bool, default=0, help="seed of the run (false: none)")
    parser.add_argument("--threshold_by", type=Literal[THRESHOLD_RULES], default="loso",
                        help="held-out scores the threshold is chosen on: loso (unseen scenarios) or cv (folds)")
    parser.add_argument("--out", type=str, required=True, help="output folder of the probe (and the feature files)")
    parser.link_arguments("out", "model.init_args.out_dir")


def run_fit(cfg) -> int:
    import sys

    import lightning.pytorch as pl

    from gaft.errors import UserError
    from gaft.evaluation.splits import SplitError
    from gaft.modules.precision import effective_precision
    from gaft.pipelines.probe_fit import fit_probe

    trainer_args = dict(cfg.trainer or {})
    if "precision" in trainer_args:
        trainer_args["precision"] = effective_precision(trainer_args["precision"],
                                                        trainer_args.get("accelerator", "auto"))
    if cfg.seed_everything is not False:
        pl.seed_everything(int(cfg.seed_everything), verbose=False)
    try:
        trainer = pl.Trainer(**trainer_args)
        result = fit_probe(trainer, cfg.model, cfg.data, cfg.out, cfg.threshold_by)
    except (UserError, SplitError, OSError) as err:
        print(f"gaft probe fit: {err}", file=sys.stderr)
        return 2
    if result is None:
        return 0
    e, fitted = result.probe.estimate, result.probe
    print(f"deployable probe ({result.record['pooling']} pooling, {result.record['training']['rows']} rows"
          f"{', features from the cache' if result.from_cache else ''}):")
    print(f"  threshold {fitted.threshold:.6g} on the logit, chosen by {fitted.threshold_by}: F2 {e['f2']:.4f}, "
          f"recall {e['recall']:.4f}, precision {e['precision']:.4f} on {e['scored_originals']} held-out originals")
    for part in e["per_held_out"]:
        print(f"    {part['held_out']}: recall {part['recall']:.4f} of {part['positives']} positives, "
              f"{part['fp']} of {part['normals']} normals above the threshold")
    print(f"probe: {result.out / 'probe.safetensors'}, {result.out / 'probe.json'}")
    print(f"features: {', '.join(str(result.out / f'features_{p}.npz') for p in cfg.model.poolings)}")
    return 0


VERBS = {"fit": Verb(FIT_HELP, add_fit_arguments, run_fit)}
