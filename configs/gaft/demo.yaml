# Stage 1 demo: the synthetic `small` traversal set, a tiny random ViT, LoRA on qkv + MLP; trains in a few
# minutes on a CPU. It checks the pipeline end to end (prior, rollout, losses, checkpoints, TensorBoard);
# its numbers say nothing about DINOv2.
#
#   python -c "from gaft.data.synth import generate; generate('synth/small', preset='small')"
#   gaft fit --config configs/gaft/demo.yaml
#   tensorboard --logdir runs/gaft_demo
seed_everything: 0
trainer:
  accelerator: cpu
  devices: 1
  precision: 32-true
  max_epochs: 3
  log_every_n_steps: 5
  logger:
    class_path: lightning.pytorch.loggers.TensorBoardLogger
    init_args:
      save_dir: runs
      name: gaft_demo
      default_hp_metric: false
  callbacks:
    - class_path: gaft.modules.callbacks.AdapterCheckpoint
      init_args:
        monitor: val/loss
        mode: min
        save_top_k: 1
        save_last: true
        filename: best
    - class_path: gaft.modules.evidence.Stage1Evidence  # stage1_evidence.{json,png} beside checkpoints/
      init_args:
        frames: 4             # held-out frames in the figure RGB | M* | R frozen | R adapted
        max_frames: null      # null: every held-out frame
        adapter: best         # the adapter Stage 2 uses
    - class_path: lightning.pytorch.callbacks.RichProgressBar
model:
  class_path: gaft.modules.stage1.GeoAnchoredAdaptation
  init_args:
    backbone:
      name: tiny
      weights: null
      img_size: 224
    adapter:
      class_path: gaft.adapters.lora_qkv_mlp.LoRAQKVMLP
      init_args:
        r: 8
        alpha: 0.5
        alpha_mode: absolute
        targets: [attn.qkv, mlp.fc1, mlp.fc2]
    beta_kl: 0.05
    lr: 2.0e-3
    weight_decay: 0.01
    warmup_frac: 0.05
    min_lr_frac: 0.0
    betas: [0.9, 0.999]
    preview_every_n_steps: 20
    preview_frames: 4
data:
  class_path: gaft.data.forent_datamodule.ForEntDataModule
  init_args:
    root: synth/small/traversal
    prior:
      class_path: gaft.priors.variants.Proximity
      init_args:
        epsilon: 0.05
        e_max: 0.5
        lam: 0.3
        d_max: 5.0
        seed_rows_frac: 0.15
        iterations: 256
        inlier_threshold: 0.02
        min_seed_points: 50
        min_inlier_frac: 0.3
        # gaft's own RANSAC choices, not in the paper (docs/method.md §14 D4.2, D4.3):
        score_points: 512       # seed points that score each hypothesis (the winner is recounted on all)
        max_tilt_deg: 80.0      # a plane tilted further from the camera's up axis is not ground; null: off
        min_camera_height: 0.15 # metres; a plane nearer the camera centre is not ground
        seed: 0
    prior_cache: null
    batch_size: 8
    val_frac: 0.1
    split_seed: 0
    shuffle_seed: null
    num_workers: 2
    size: 224
    crop: 448
    pin_memory: false
