# The demo study (`make demo`): the synthetic `small` benchmark, the tiny random ViT, four methods, three
# Stage 1 seeds, ten LOSO repetitions; about ten minutes on two CPU cores. It checks the whole pipeline
# (Stage 1 fits, Stage 2 protocol, supervised baseline, paired statistics, report); its numbers say
# nothing about DINOv2 or the paper's benchmark.
#
#   gaft synth --out synth/small --preset small --workers 2
#   gaft study --config configs/study/demo.yaml
name: demo
out: runs/study/demo
data:
  traversal: synth/small/traversal
  hazard: synth/small/hazard
backbone:
  name: tiny
  weights: null
seeds: [0, 1, 2]
protocol:
  repetitions: 10
  seed: 0
  folds: 5
report:
  reference: gaft_qkv_mlp
  draws: 10000
  seed: 0
overrides:  # values over the configs of every step of a kind: CPU settings for two cores, a shorter Stage 1
  stage1:
    data: {num_workers: 2}
    trainer: {accelerator: cpu, max_epochs: 2}
  probe:
    data: {num_workers: 2}
    trainer: {accelerator: cpu}
    model: {protocol: {tensorboard: false}}
  supervised:
    protocol: {tensorboard: false}
methods:
  - name: frozen_rollout
    kind: frozen
    probe: configs/probe/frozen_rollout.yaml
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
