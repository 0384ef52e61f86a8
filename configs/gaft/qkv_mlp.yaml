# GAFT QKV+MLP: the paper's reported configuration (docs/method.md §7-§8): LoRA r = 32, alpha = 0.5 on attn.qkv,
# mlp.fc1 and mlp.fc2 of a frozen DINOv2 ViT-S/14; L = L_geo + 0.05 L_KL; AdamW 5e-4, wd 0.01, cosine with
# 5% warm-up; batch 32, 10 epochs; 5% of sequences held out; best checkpoint by val/loss.
#
#   gaft fit --config configs/gaft/qkv_mlp.yaml --data.root DIR --model.backbone.weights FILE --seed_everything 3
#
# bf16-mixed is used on a GPU; on a machine without one, gaft runs fp32 (docs/method.md §8).
seed_everything: 0
trainer:
  accelerator: auto
  devices: 1
  precision: bf16-mixed
  max_epochs: 10
  log_every_n_steps: 10
  logger:
    class_path: lightning.pytorch.loggers.TensorBoardLogger
    init_args:
      save_dir: runs
      name: gaft_qkv_mlp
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
      name: dinov2_vits14
      weights: null           # --model.backbone.weights FILE (the DINOv2 ViT-S/14 release, timm or HF)
      img_size: 224
    adapter:
      class_path: gaft.adapters.lora_qkv_mlp.LoRAQKVMLP
      init_args:
        r: 32
        alpha: 0.5
        alpha_mode: absolute
        targets: [attn.qkv, mlp.fc1, mlp.fc2]
    beta_kl: 0.05
    lr: 5.0e-4
    weight_decay: 0.01
    warmup_frac: 0.05
    min_lr_frac: 0.0
    betas: [0.9, 0.999]
    preview_every_n_steps: 200
    preview_frames: 8
data:
  class_path: gaft.data.forent_datamodule.ForEntDataModule
  init_args:
    root: null                # --data.root DIR (holds manifest.csv)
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
    prior_cache: null         # or the --out folder of 'gaft prior' made with the parameters above
    batch_size: 32
    val_frac: 0.05
    split_seed: 0
    shuffle_seed: null        # null: follow seed_everything
    num_workers: 8
    size: 224
    crop: 448
    pin_memory: true
