# The demo's stand-in for DINOv2 (`make demo`): a compact ViT (compact_xs14: 96 wide, 4 blocks, 3 heads,
# patch 14) pretrained by gaft on the geometry of the synthetic pretraining corpus: per-patch inverse
# depth, surface normal and height above the RANSAC ground plane (docs/method.md §16). No hazard label,
# no frame of the benchmark (its own scenes: gaft synth --preset pretrain).
#
#   gaft synth --out synth/pretrain --preset pretrain --seed 1 --workers 2
#   gaft pretrain --config configs/pretrain/demo.yaml
#   tensorboard --logdir runs/pretrain/demo/tensorboard
out: runs/pretrain/demo
max_steps: 100
seed: 0
val_every_n_steps: 100
accelerator: cpu
backbone:
  name: compact_xs14
  weights: null
  img_size: 112
objective: geometry
lr: 2.0e-3
weight_decay: 0.05
warmup_frac: 0.05
min_lr_frac: 0.05
flip: true
jitter: 0.2
preview_every_n_steps: 100
preview_frames: 4
data:
  root: synth/pretrain/traversal
  batch_size: 32
  size: 112
  crop: 448
  patch: 14
  val_frac: 0.1
  split_seed: 0
  shuffle_seed: 0
  num_workers: 2
