# Table 3 ablation "Prior variant" = height_band: stacked on configs/gaft/qkv.yaml (GAFT QKV, RANSAC prior, r =
# 32, beta_kl = 0.05), it sets the prior to HeightBand (Eq. 1 without the distance decay: every pixel of the
# height band weighs 1) and names the run gaft_qkv_prior_height_band; every other value comes from qkv.yaml. A
# class swap: init_args lists every argument of the new class, so none falls back to a code default.
#
#   gaft fit --config configs/gaft/qkv.yaml --config configs/ablations/prior_height_band.yaml \
#            --data.root TRAVERSAL_DIR --model.backbone.weights FILE --seed_everything 0
#   gaft test --config configs/probe/gaft.yaml --data.root HAZARD_DIR --model.backbone.weights FILE \
#            --model.adapter runs/gaft_qkv_prior_height_band/version_0/checkpoints/best.adapter.safetensors \
#            --model.run 0 --model.method gaft_qkv \
#            --model.out_dir 'runs/probe/{method}_prior_height_band/run{run}'
model:
  init_args:
    ablation: {group: prior, setting: "height_band"}  # recorded in the adapter files; gaft test reads it
data:
  init_args:
    prior:
      class_path: gaft.priors.variants.HeightBand
      init_args:
        epsilon: 0.05
        e_max: 0.5
        d_max: 5.0
        seed_rows_frac: 0.15
        iterations: 256
        inlier_threshold: 0.02
        min_seed_points: 50
        min_inlier_frac: 0.3
        score_points: 512
        max_tilt_deg: 80.0
        min_camera_height: 0.15
        seed: 0
trainer:
  logger:
    init_args:
      name: gaft_qkv_prior_height_band  # keeps this setting's runs apart from the base's
