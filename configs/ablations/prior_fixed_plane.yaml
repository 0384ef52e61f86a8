# Table 3 ablation "Prior variant" = fixed_plane: stacked on configs/gaft/qkv.yaml (GAFT QKV, RANSAC prior, r =
# 32, beta_kl = 0.05), it sets the prior to FixedPlane (Eq. 1 with the ground plane of a known camera mount
# instead of RANSAC) and names the run gaft_qkv_prior_fixed_plane; every other value comes from qkv.yaml. A
# class swap: init_args lists every argument of the new class, so none falls back to a code default.
#
#   gaft fit --config configs/gaft/qkv.yaml --config configs/ablations/prior_fixed_plane.yaml \
#            --data.root TRAVERSAL_DIR --model.backbone.weights FILE --seed_everything 0
#   gaft test --config configs/probe/gaft.yaml --data.root HAZARD_DIR --model.backbone.weights FILE \
#            --model.adapter runs/gaft_qkv_prior_fixed_plane/version_0/checkpoints/best.adapter.safetensors \
#            --model.run 0 --model.method gaft_qkv \
#            --model.out_dir 'runs/probe/{method}_prior_fixed_plane/run{run}'
model:
  init_args:
    ablation: {group: prior, setting: "fixed_plane"}  # recorded in the adapter files; gaft test reads it
data:
  init_args:
    prior:
      class_path: gaft.priors.variants.FixedPlane
      init_args:
        camera_height: 0.4   # metres above the ground: set your robot's
        pitch_deg: 20.0      # downward pitch of the camera
        roll_deg: 0.0
        epsilon: 0.05
        e_max: 0.5
        lam: 0.3
        d_max: 5.0
        seed: 0
trainer:
  logger:
    init_args:
      name: gaft_qkv_prior_fixed_plane  # keeps this setting's runs apart from the base's
