# Stage 2 of GAFT (Table 1 "GAFT QKV", "GAFT QKV+MLP"): DINOv2 ViT-S/14 with the adapter file of one Stage-1
# run, patch tokens pooled by attention rollout, affine focal-loss probe, 50 repetitions of LOSO. The method
# name is required (the report's tables are keyed by it) and `run` pairs it with other methods:
#
#   gaft test --config configs/probe/gaft.yaml --data.root HAZARD_DIR \
#             --model.backbone.weights dinov2_vits14_pretrain.pth --model.method gaft_qkv_mlp \
#             --model.adapter runs/gaft_qkv_mlp/version_0/checkpoints/best.adapter.safetensors --model.run 3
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
      weights: null  # --model.backbone.weights FILE: the weights the adapter was trained on (checked by hash)
      img_size: 224
    adapter: null  # --model.adapter FILE.safetensors (required)
    require_adapter: true
    pooling: [rollout, mean, cls]
    # method: required, e.g. --model.method gaft_qkv_mlp (the report's tables are keyed by it)
    run: null  # --model.run N: the Stage-1 seed
    out_dir: runs/probe/{method}/run{run}
    protocol: {}  # the paper's LOSO settings: gaft.evaluation.protocol.ProtocolConfig (--print_config)
data:
  class_path: gaft.data.hazard_datamodule.HazardDataModule
  init_args:
    root: null  # --data.root HAZARD_DIR
    batch_size: 32
    num_workers: 4
    variants: 20
    augment_seed: 0
    size: 224
    crop: 448
