# Table 3 ablation "Prior variant" = proximity: stacked on configs/gaft/qkv.yaml (GAFT QKV, RANSAC prior, r =
# 32, beta_kl = 0.05), it sets the prior to Proximity (paper Eq. 1 with a RANSAC ground plane: the base's prior,
# stated explicitly) and names the run gaft_qkv_prior_proximity; every other value comes from qkv.yaml. A class
# swap: init_args lists every argument of the new class, so none falls back to a code default.
#
#   gaft fit --config configs/gaft/qkv.yaml --config configs/ablations/prior_proximity.yaml \
#            --data.root TRAVERSAL_DIR --model.backbone.weights FILE --seed_everything 0
#   gaft test --config configs/probe/gaft.yaml --data.root HAZARD_DIR --model.backbone.weights FILE \
#            --model.adapter runs/gaft_qkv_prior_proximity/version_0/checkpoints/best.adapter.safetensors \
#            --model.run 0 --model.method gaft_qkv \
#            --model.out_dir 'runs/probe/{method}_prior_proximity/run{run}'
model:
  init_args:
    ablation: {group: prior, setting: "proximity"}  # recorded in the adapter files; gaft test reads it
data:
  init_args:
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
        score_points: 512
        max_tilt_deg: 80.0
        min_camera_height: 0.15
        seed: 0
trainer:
  logger:
    init_args:
      name: gaft_qkv_prior_proximity  # keeps this setting's runs apart from the base's
