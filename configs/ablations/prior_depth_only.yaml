# Table 3 ablation "Prior variant" = depth_only: stacked on configs/gaft/qkv.yaml (GAFT QKV, RANSAC prior, r =
# 32, beta_kl = 0.05), it sets the prior to DepthOnly (the distance decay of every valid pixel, no ground plane
# and no height band) and names the run gaft_qkv_prior_depth_only; every other value comes from qkv.yaml. A
# class swap: init_args lists every argument of the new class, so none falls back to a code default.
#
#   gaft fit --config configs/gaft/qkv.yaml --config configs/ablations/prior_depth_only.yaml \
#            --data.root TRAVERSAL_DIR --model.backbone.weights FILE --seed_everything 0
#   gaft test --config configs/probe/gaft.yaml --data.root HAZARD_DIR --model.backbone.weights FILE \
#            --model.adapter runs/gaft_qkv_prior_depth_only/version_0/checkpoints/best.adapter.safetensors \
#            --model.run 0 --model.method gaft_qkv \
#            --model.out_dir 'runs/probe/{method}_prior_depth_only/run{run}'
model:
  init_args:
    ablation: {group: prior, setting: "depth_only"}  # recorded in the adapter files; gaft test reads it
data:
  init_args:
    prior:
      class_path: gaft.priors.variants.DepthOnly
      init_args:
        lam: 0.3
        d_max: 5.0
        seed: 0
trainer:
  logger:
    init_args:
      name: gaft_qkv_prior_depth_only  # keeps this setting's runs apart from the base's
