# Stage 2 pooling control (Table 3 "Frozen pooling", mean patch; paper F2 0.0588): frozen DINOv2 ViT-S/14, one
# vector per frame from the mean of the patch tokens instead of rollout pooling, the same probe and 50
# repetitions of LOSO. This file equals frozen_rollout.yaml except for pooling, method and the output folders
# (a test checks it). All three poolings share one cached forward when they share a feature cache
# (--model.cache_dir DIR, as a study does): after frozen_rollout.yaml it reads the cache only.
#
#   gaft test --config configs/probe/frozen_mean.yaml --data.root HAZARD_DIR \
#             --model.backbone.weights dinov2_vits14_pretrain.pth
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
    pooling: [mean, rollout, cls]  # the first is evaluated; all are cached
    method: frozen_mean
    run: null
    out_dir: runs/probe/frozen_mean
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
