# Supervised baseline demo on a CPU: Sup-LoRA QKV with the tiny random ViT on the synthetic `small` hazard set,
# 2 epochs per (repetition, direction), 3 repetitions (6 trainings, a few minutes). It checks the pipeline end to
# end (splits, per-split training, adapter files, extraction, protocol); its numbers say nothing about DINOv2.
# The synthetic set plants scenario-specific cues (light logs, dark protrusions, per-scenario tint), so expect
# the paper's Table 2 pattern: high inner-CV and outer-train F2, low LOSO F2.
#
#   python -c "from gaft.data.synth import generate; generate('synth/small', preset='small')"
#   gaft supervised --config configs/baselines/demo_sup_lora_qkv.yaml            # --seed N for more runs
method: sup_lora_qkv
seed: 0
out_dir: runs/baselines/demo_{method}/run{run}
retrain_every_repetition: true
tensorboard: true
backbone:
  name: tiny
  weights: null
  img_size: 224
adapter:
  class_path: gaft.adapters.lora_qkv.LoRAQKV
  init_args:
    r: 8
    alpha: 0.5
    alpha_mode: absolute
    targets: [attn.qkv]
training:
  pooling: rollout
  lr: 2.0e-3
  weight_decay: 0.01
  head_weight_decay: 0.0
  warmup_frac: 0.0
  min_lr_frac: 0.0
  betas: [0.9, 0.999]
  alpha: 0.75
  gamma: 2.0
trainer:
  accelerator: cpu
  devices: 1
  precision: 32-true
  max_epochs: 2
  log_every_n_steps: 5
  enable_progress_bar: true
  enable_model_summary: false
pooling: rollout
protocol:  # only what differs from the paper's settings (gaft.evaluation.protocol.ProtocolConfig)
  repetitions: 3
  chunk: 3
data:
  class_path: gaft.data.hazard_datamodule.HazardDataModule
  init_args:
    root: synth/small/hazard
    batch_size: 32
    num_workers: 2
    variants: 20
    augment_seed: 0
    size: 224
    crop: 448
