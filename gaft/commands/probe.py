"""The deployable probe: one probe on a whole hazard set, with the threshold a robot alarms at.

    gaft probe fit --config configs/probe/gaft.yaml --data.root HAZARD_DIR \\
        --model.backbone.weights dinov2_vits14_pretrain.pth --model.method gaft_qkv_mlp \\
        --model.adapter runs/gaft_qkv_mlp/version_0/checkpoints/best.adapter.safetensors \\
        --out runs/deploy/probe                                  # threshold by grouped out-of-fold scores
    gaft probe fit ... --threshold_by false_alarms --false_alarms_per_1k 2 --alarm 3/5   # a false-alarm budget

The config is a probe config of ``gaft test`` (``model``: the feature extractor with backbone, adapter, pooling
and protocol settings; ``data``: the hazard set; ``trainer``: the Lightning Trainer of the feature
extraction), unchanged; features come from the same cache. One probe is trained on every row (all scenarios'
positives with their variants, all normals) with the protocol's probe settings; its threshold is chosen on
held-out scores (docs/method.md D9.13, D9.15): ``--threshold_by cv`` (default) F2-optimal on grouped
out-of-fold scores, on the final probe's scale; ``false_alarms`` the threshold that keeps alarm onsets on
held-out normal sequences at or under ``--false_alarms_per_1k`` per 1,000 frames under the temporal rule
``--alarm k/n``; ``loso`` F2-optimal on per-scenario probes (warns: their logits live on another scale).
Writes ``OUT/probe.safetensors``, ``OUT/probe.json`` and ``OUT/features_<pooling>.npz``; ``gaft export`` reads them.
"""

from __future__ import annotations

from typing import Any, Literal

from gaft.commands import Verb

HELP = "the deployable probe: fit one probe on a whole hazard set and choose its threshold (gaft probe fit)"
FIT_HELP = "fit the deployable probe of one backbone (+ adapter) on a hazard set; writes probe.safetensors + .json"


def add_fit_arguments(parser) -> None:
    from gaft.data.hazard_datamodule import HazardDataModule
    from gaft.evaluation.deploy_probe import DEFAULT_RULE, THRESHOLD_RULES
    from gaft.modules.extractor import HazardFeatureExtractor

    parser.add_subclass_arguments(HazardFeatureExtractor, "model", required=True,
                                  help="the feature extractor of a probe config (backbone, adapter, pooling, protocol)")
    parser.add_subclass_arguments(HazardDataModule, "data", required=True, help="the hazard set")
    parser.add_argument("--trainer", type=dict[str, Any], default={},
                        help="Lightning Trainer arguments of the feature extraction (accelerator, devices, ...)")
    parser.add_argument("--seed_everything", type=int | bool, default=0, help="seed of the run (false: none)")
    parser.add_argument("--threshold_by", type=Literal[THRESHOLD_RULES], default=DEFAULT_RULE,
                        help="cv: F2-optimal on grouped out-of-fold scores (default); false_alarms: a false-alarm "
                             "budget (--false_alarms_per_1k); loso: F2-optimal on per-scenario probes (another "
                             "scale: warns)")
    parser.add_argument("--false_alarms_per_1k", type=float | None, default=None,
                        help="with --threshold_by false_alarms: alarm onsets per 1,000 normal frames allowed")
    parser.add_argument("--alarm", type=str, default="1/1",
                        help="temporal alarm rule k/n the detector will run with (the budget and the event metrics "
                             "are measured under it)")
    parser.add_argument("--out", type=str, required=True, help="output folder of the probe (and the feature files)")
    parser.add_argument("--allow_adapter_without_json", type=bool, default=False,
                        help="fit on an adapter file whose JSON record (NAME.json) is missing, trusting the record "
                             "in its safetensors header")


def run_fit(cfg) -> int:
    import sys
    import warnings

    import lightning.pytorch as pl

    from gaft.deploy.bundle import describe_threshold_rule
    from gaft.errors import UserError
    from gaft.evaluation.deploy_probe import ThresholdScaleWarning
    from gaft.evaluation.events import AlarmRuleError, parse_alarm
    from gaft.evaluation.splits import SplitError
    from gaft.modules.precision import effective_precision
    from gaft.pipelines.probe_fit import run_probe_fit

    trainer_args = dict(cfg.trainer or {})
    if "precision" in trainer_args:
        trainer_args["precision"] = effective_precision(trainer_args["precision"],
                                                        trainer_args.get("accelerator", "auto"))
    if cfg.seed_everything is not False:
        pl.seed_everything(int(cfg.seed_everything), verbose=False)
    try:
        parse_alarm(cfg.alarm)
        trainer = pl.Trainer(**trainer_args)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ThresholdScaleWarning)  # printed below, once, as one line
            result = run_probe_fit(trainer, cfg.model, cfg.data, cfg.out, cfg.threshold_by,
                                   cfg.false_alarms_per_1k, cfg.alarm, cfg.allow_adapter_without_json)
    except (UserError, SplitError, AlarmRuleError, OSError) as err:
        print(f"gaft probe fit: {err}", file=sys.stderr)
        return 2
    if result is None:
        return 0
    e, fitted = result.probe.estimate, result.probe
    print(f"deployable probe ({result.record['pooling']} pooling, {result.record['training']['rows']} rows"
          f"{', features from the cache' if result.from_cache else ''}):")
    print(f"  threshold {fitted.threshold:.6g} on the logit, chosen by {fitted.threshold_by}: F2 {e['f2']:.4f}, "
          f"recall {e['recall']:.4f}, precision {e['precision']:.4f} on {e['scored_originals']} held-out originals")
    print(f"  {describe_threshold_rule(fitted.threshold_rule)}")
    if fitted.threshold_rule.get("warning"):
        print(f"  warning: {fitted.threshold_rule['warning']}", file=sys.stderr)
    if e.get("degenerate"):
        print(f"  warning: {e['degenerate']}", file=sys.stderr)
    for part in e["per_held_out"]:
        print(f"    {part['held_out']}: recall {part['recall']:.4f} of {part['positives']} positives, "
              f"{part['fp']} of {part['normals']} normals above the threshold")
    print(f"probe: {result.out / 'probe.safetensors'}, {result.out / 'probe.json'}")
    print(f"features: {', '.join(str(result.out / f'features_{p}.npz') for p in cfg.model.poolings)}")
    return 0


VERBS = {"fit": Verb(FIT_HELP, add_fit_arguments, run_fit)}
