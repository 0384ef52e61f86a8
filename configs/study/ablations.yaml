# Table 3 of the paper: frozen pooling controls, β_kl, LoRA rank and prior variant of GAFT QKV, five Stage 1
# seeds, 50 repetitions; and gaft's own rows for the reading of LoRA's α (docs/method.md §14 D7.1).
# Placeholders as in paper.yaml:
#
#   gaft study --config configs/study/ablations.yaml --data.traversal DIR --data.hazard DIR \
#              --backbone.weights dinov2_vits14_pretrain.pth
#
# Each ablation stacks one file of configs/ablations/ on configs/gaft/qkv.yaml. The paper's default (β_kl =
# 0.05, r = 32, alpha = 0.5 absolute, proximity prior) is trained once and evaluated under each family's label
# (stage1_of), so its five fits are not repeated for the rank = 32, alpha absolute and proximity rows. The rank
# rows keep the absolute scale 0.5 at every r; under the ratio reading the scale would be alpha / r and change
# with the rank. The fixed_plane prior needs the camera mount of your traversal set: set camera_height /
# pitch_deg in configs/ablations/prior_fixed_plane.yaml.
name: ablations
out: runs/study/ablations
data:
  traversal: DATA/forent
  hazard: DATA/hazard
backbone:
  name: dinov2_vits14
  weights: WEIGHTS/dinov2_vits14_pretrain.pth
seeds: 5
protocol:
  repetitions: 50
  seed: 0
  folds: 5
report:
  reference: frozen_rollout
  draws: 10000
  seed: 0
methods:
  # frozen pooling (Table 3 "Frozen pooling"): the three share one backbone forward through the feature cache
  - {name: frozen_rollout, kind: frozen, probe: configs/probe/frozen_rollout.yaml}
  - {name: frozen_mean, kind: frozen, probe: configs/probe/frozen_mean.yaml}
  - {name: frozen_cls, kind: frozen, probe: configs/probe/frozen_cls.yaml}

  # β_kl (QKV, RANSAC prior, r = 32)
  - {name: gaft_qkv, kind: gaft, group: beta_kl, setting: "0.001", probe: configs/probe/gaft.yaml,
     stage1: [configs/gaft/qkv.yaml, configs/ablations/beta_kl_0.001.yaml]}
  - {name: gaft_qkv, kind: gaft, group: beta_kl, setting: "0.005", probe: configs/probe/gaft.yaml,
     stage1: [configs/gaft/qkv.yaml, configs/ablations/beta_kl_0.005.yaml]}
  - {name: gaft_qkv, kind: gaft, group: beta_kl, setting: "0.01", probe: configs/probe/gaft.yaml,
     stage1: [configs/gaft/qkv.yaml, configs/ablations/beta_kl_0.01.yaml]}
  - {name: gaft_qkv, kind: gaft, group: beta_kl, setting: "0.05", id: gaft_qkv-default, probe: configs/probe/gaft.yaml,
     stage1: [configs/gaft/qkv.yaml, configs/ablations/beta_kl_0.05.yaml]}

  # LoRA rank (β_kl = 0.05)
  - {name: gaft_qkv, kind: gaft, group: rank, setting: "8", probe: configs/probe/gaft.yaml,
     stage1: [configs/gaft/qkv.yaml, configs/ablations/rank_8.yaml]}
  - {name: gaft_qkv, kind: gaft, group: rank, setting: "16", probe: configs/probe/gaft.yaml,
     stage1: [configs/gaft/qkv.yaml, configs/ablations/rank_16.yaml]}
  - {name: gaft_qkv, kind: gaft, group: rank, setting: "32", probe: configs/probe/gaft.yaml,
     stage1_of: gaft_qkv-default}

  # reading of LoRA's alpha (r = 32, alpha = 0.5): absolute scale 0.5 (the default) or alpha / r = 0.0156
  - {name: gaft_qkv, kind: gaft, group: alpha, setting: absolute, probe: configs/probe/gaft.yaml,
     stage1_of: gaft_qkv-default}
  - {name: gaft_qkv, kind: gaft, group: alpha, setting: ratio, probe: configs/probe/gaft.yaml,
     stage1: [configs/gaft/qkv.yaml, configs/ablations/alpha_ratio.yaml]}

  # prior variant (docs/method.md §4)
  - {name: gaft_qkv, kind: gaft, group: prior, setting: proximity, probe: configs/probe/gaft.yaml,
     stage1_of: gaft_qkv-default}
  - {name: gaft_qkv, kind: gaft, group: prior, setting: height_band, probe: configs/probe/gaft.yaml,
     stage1: [configs/gaft/qkv.yaml, configs/ablations/prior_height_band.yaml]}
  - {name: gaft_qkv, kind: gaft, group: prior, setting: depth_only, probe: configs/probe/gaft.yaml,
     stage1: [configs/gaft/qkv.yaml, configs/ablations/prior_depth_only.yaml]}
  - {name: gaft_qkv, kind: gaft, group: prior, setting: fixed_plane, probe: configs/probe/gaft.yaml,
     stage1: [configs/gaft/qkv.yaml, configs/ablations/prior_fixed_plane.yaml]}
