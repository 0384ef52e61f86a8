# Table 1 of the paper: every row, ten Stage 1 seeds, 50 repetitions of leave-one-scenario-out, then
# Tables 1-2, paired ΔF2 and Figure 2 in OUT/report. DATA/... and WEIGHTS/... are placeholders: set them
# here or on the command line:
#
#   gaft study --config configs/study/paper.yaml --data.traversal DIR --data.hazard DIR \
#              --backbone.weights dinov2_vits14_pretrain.pth
#   gaft study --config configs/study/paper.yaml ... --dry_run      # the steps, their state, configs and values
#
# Resumable: interrupt it at any time and rerun the same command. Seeds are the Stage 1 seeds of GAFT and
# the training seeds of the supervised baselines; the protocol seed fixes the splits, shared by all methods.
name: paper
out: runs/study/paper
data:
  traversal: DATA/forent    # RGB-D traversal set (manifest.csv, docs/method.md §2.1)
  hazard: DATA/hazard       # hazard set (manifest.csv, docs/method.md §2.2)
backbone:
  name: dinov2_vits14
  weights: WEIGHTS/dinov2_vits14_pretrain.pth
seeds: 10
protocol:
  repetitions: 50
  seed: 0
  folds: 5
report:
  reference: gaft_qkv_mlp
  draws: 10000
  seed: 0
methods:
  - name: frozen_rollout
    kind: frozen
    probe: configs/probe/frozen_rollout.yaml
  - name: sup_lora_qkv
    kind: supervised
    config: configs/baselines/sup_lora_qkv.yaml
  - name: sup_lora_qkv_mlp
    kind: supervised
    config: configs/baselines/sup_lora_qkv_mlp.yaml
  - name: vpt_deep
    kind: supervised
    config: configs/baselines/vpt_deep.yaml
  - name: adaptformer
    kind: supervised
    config: configs/baselines/adaptformer.yaml
  - name: gaft_qkv
    kind: gaft
    stage1: [configs/gaft/qkv.yaml]
    probe: configs/probe/gaft.yaml
  - name: gaft_qkv_mlp
    kind: gaft
    stage1: [configs/gaft/qkv_mlp.yaml]
    probe: configs/probe/gaft.yaml
