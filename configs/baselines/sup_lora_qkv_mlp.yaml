# Sup-LoRA QKV+MLP (docs/method.md §10, Tables 1-2): LoRA r = 32, alpha = 0.5 on attn.qkv, mlp.fc1, mlp.fc2 (2,064,384
# parameters), trained end to end with an affine head on hazard labels only (no Stage 1 geometry), focal loss
# (alpha 0.75, gamma 2), AdamW lr 5e-4, 10 epochs, batch 32, on each (repetition, direction)'s outer training
# set (originals + 20 variants per positive); then frozen and evaluated by the Stage 2 protocol (rollout
# pooling, new probe, inner-CV threshold, 50 repetitions).
# One command runs one seed; --seed N is the run index that pairs it with GAFT run N:
#
#   gaft supervised --config configs/baselines/sup_lora_qkv_mlp.yaml --data.root HAZARD_DIR \
#                   --backbone.weights dinov2_vits14_pretrain.pth --seed 0
#
# Costs 2 x 50 trainings per seed; retrain_every_repetition: false trains 2 (one per direction, on
# repetition 0) but then later test normals were seen in training (noted in summary.json).
# bf16-mixed is used on a GPU; on a machine without one, gaft runs fp32 (docs/method.md §8).
method: sup_lora_qkv_mlp
seed: 0
out_dir: runs/baselines/{method}/run{run}
retrain_every_repetition: true
tensorboard: true
backbone:
  name: dinov2_vits14
  weights: null           # --backbone.weights FILE (the DINOv2 ViT-S/14 release, timm or HF)
  img_size: 224
adapter:
  class_path: gaft.adapters.lora_qkv_mlp.LoRAQKVMLP
  init_args:
    r: 32
    alpha: 0.5
    alpha_mode: absolute
    targets: [attn.qkv, mlp.fc1, mlp.fc2]
training:
  pooling: rollout        # what the head sees during training
  lr: 5.0e-4
  weight_decay: 0.01
  head_weight_decay: 0.0
  warmup_frac: 0.0
  min_lr_frac: 0.0
  betas: [0.9, 0.999]
  alpha: 0.75
  gamma: 2.0
trainer:                  # Lightning Trainer arguments of each (repetition, direction)'s training
  accelerator: auto
  devices: 1
  precision: bf16-mixed
  max_epochs: 10
  log_every_n_steps: 10
  enable_progress_bar: true
  enable_model_summary: false
pooling: rollout          # features the protocol evaluates
protocol: {}  # the paper's LOSO settings: gaft.evaluation.protocol.ProtocolConfig (--print_config)
data:
  class_path: gaft.data.hazard_datamodule.HazardDataModule
  init_args:
    root: null            # --data.root HAZARD_DIR (holds manifest.csv)
    batch_size: 32        # training and extraction
    num_workers: 4
    variants: 20
    augment_seed: 0
    size: 224
    crop: 448
