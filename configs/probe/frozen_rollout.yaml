# Stage 2, the frozen baseline (Table 1 "frozen", Table 3 "rollout"): frozen DINOv2 ViT-S/14, patch tokens
# pooled by attention rollout, affine focal-loss probe, 50 repetitions of leave-one-scenario-out.
# Features of every pooling in `pooling` are cached (in OUT/cache, or a shared --model.cache_dir DIR), so
# the `mean` / `cls` controls (frozen_mean.yaml, frozen_cls.yaml) given the same cache reuse this forward:
#
#   gaft test --config configs/probe/frozen_rollout.yaml --data.root HAZARD_DIR \
#             --model.backbone.weights dinov2_vits14_pretrain.pth --model.cache_dir runs/cache/features
#   gaft test --config configs/probe/frozen_mean.yaml --data.root HAZARD_DIR \
#             --model.backbone.weights dinov2_vits14_pretrain.pth --model.cache_dir runs/cache/features
trainer:
  accelerator: auto
  devices: 1
  precision: 32-true
  logger: false
  enable_checkpointing: false
model:
  class_path: gaft.pipelines.hazard.hazard_evaluation
  init_args:
    backbone:
      name: dinov2_vits14
      weights: null  # --model.backbone.weights FILE (without it: random init, with a warning)
      img_size: 224
    adapter: null
    pooling: [rollout, mean, cls]  # the first is evaluated; all are cached
    method: frozen_rollout
    run: null
    out_dir: runs/probe/frozen_rollout
    protocol: {}  # the paper's LOSO settings: gaft.evaluation.protocol.ProtocolConfig (--print_config)
data:
  class_path: gaft.data.hazard_datamodule.HazardDataModule
  init_args:
    root: null  # --data.root HAZARD_DIR (holds manifest.csv)
    batch_size: 32
    num_workers: 4
    variants: 20
    augment_seed: 0
    size: 224
    crop: 448
