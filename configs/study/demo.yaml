# The demo study (`make demo`): the synthetic `small` benchmark, the stand-in backbone, six methods, three
# Stage 1 seeds, ten LOSO repetitions; a few minutes on two CPU cores.
#
# The backbone is a compact ViT pretrained by gaft on synthetic depth: a stand-in for DINOv2 (whose weights
# cannot be shipped): compact_xs14 (96 wide, 4 blocks, patch 14) trained by `gaft pretrain` on the geometry
# of its own label-free corpus (configs/pretrain/demo.yaml, docs/method.md §16), at 112 px (8×8 patches).
# Its numbers are the synthetic benchmark's, not DINOv2's or the paper's.
#
#   gaft synth --out synth/small --preset small --workers 2
#   gaft synth --out synth/pretrain --preset pretrain --seed 1 --workers 2
#   gaft pretrain --config configs/pretrain/demo.yaml
#   gaft study --config configs/study/demo.yaml
name: demo
out: runs/study/demo
data:
  traversal: synth/small/traversal
  hazard: synth/small/hazard
backbone:
  name: compact_xs14
  weights: runs/pretrain/demo/backbone.safetensors
seeds: [0, 1, 2]
protocol:
  repetitions: 10
  seed: 0
  folds: 5
report:
  reference: gaft_qkv_mlp
  draws: 10000
  seed: 0
overrides:  # values over the configs of every step of a kind: CPU settings for two cores, 112 px, a shorter Stage 1
  stage1:
    data: {num_workers: 2, size: 112}
    model: {backbone: {img_size: 112}}
    trainer: {accelerator: cpu, max_epochs: 2}
  probe:
    data: {num_workers: 2, size: 112}
    model: {backbone: {img_size: 112}, protocol: {tensorboard: false}}
    trainer: {accelerator: cpu}
  supervised:
    data: {size: 112}
    backbone: {img_size: 112}
    protocol: {tensorboard: false}
methods:
  - name: frozen_rollout
    kind: frozen
    probe: configs/probe/frozen_rollout.yaml
  - name: frozen_mean  # the same cached features, mean pooling (Table 3's pooling controls)
    kind: frozen
    probe: configs/probe/frozen_mean.yaml
  - name: frozen_cls
    kind: frozen
    probe: configs/probe/frozen_cls.yaml
  - name: sup_lora_qkv
    kind: supervised
    config: configs/baselines/demo_sup_lora_qkv.yaml
    # one training (of one epoch) per (seed, direction) on repetition 0 instead of one per repetition: the
    # later test normals were seen in training (the summary says so); it keeps the demo within its time
    overrides:
      retrain_every_repetition: false
      trainer: {max_epochs: 1}
  - name: gaft_qkv
    kind: gaft
    stage1: [configs/gaft/demo.yaml, configs/gaft/demo_qkv.yaml]
    probe: configs/probe/gaft.yaml
  - name: gaft_qkv_mlp
    kind: gaft
    stage1: [configs/gaft/demo.yaml]
    probe: configs/probe/gaft.yaml
