# Stage 2 demo on a CPU: the tiny random ViT on the synthetic `tiny` hazard set, rollout pooling, 5 repetitions.
# It checks the pipeline end to end (data, augmentation, features, cache, probe, protocol); its numbers say
# nothing about DINOv2.
#
#   python -c "from gaft.data.synth import generate; generate('synth/tiny', preset='tiny')"   # writes synth/tiny/hazard
#   gaft test --config configs/probe/demo_frozen.yaml
#   gaft loso --features runs/probe/demo_frozen/features_mean.npz --out runs/probe/demo_frozen_mean \
#             --protocol.repetitions 5 --protocol.folds 3
seed_everything: 0
trainer:
  accelerator: cpu
  devices: 1
  precision: 32-true
  logger: false
  enable_checkpointing: false
model:
  class_path: gaft.pipelines.hazard.hazard_evaluation
  init_args:
    backbone:
      name: tiny
      weights: null
      img_size: 224
    adapter: null
    pooling: [rollout, mean, cls]
    method: demo_frozen
    run: null
    out_dir: runs/probe/demo_frozen
    protocol:  # only what differs from the paper's settings (gaft.evaluation.protocol.ProtocolConfig)
      repetitions: 5
      folds: 3
      chunk: 5
data:
  class_path: gaft.data.hazard_datamodule.HazardDataModule
  init_args:
    root: synth/tiny/hazard
    batch_size: 32
    num_workers: 0
    variants: 20
    augment_seed: 0
    size: 224
    crop: 448
