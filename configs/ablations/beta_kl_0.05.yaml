# Table 3 ablation "beta_kl, QKV/RANSAC" = 0.05: stacked on configs/gaft/qkv.yaml (GAFT QKV, RANSAC prior, r =
# 32, beta_kl = 0.05), it sets model.beta_kl (the weight of L_KL) and names the run gaft_qkv_beta_kl_0.05; every
# other value comes from qkv.yaml.
#
#   gaft fit --config configs/gaft/qkv.yaml --config configs/ablations/beta_kl_0.05.yaml \
#            --data.root TRAVERSAL_DIR --model.backbone.weights FILE --seed_everything 0
#   gaft test --config configs/probe/gaft.yaml --data.root HAZARD_DIR --model.backbone.weights FILE \
#            --model.adapter runs/gaft_qkv_beta_kl_0.05/version_0/checkpoints/best.adapter.safetensors \
#            --model.run 0 --model.method gaft_qkv \
#            --model.out_dir 'runs/probe/{method}_beta_kl_0.05/run{run}'
model:
  init_args:
    ablation: {group: beta_kl, setting: "0.05"}  # recorded in the adapter files; gaft test reads it
    beta_kl: 0.05
trainer:
  logger:
    init_args:
      name: gaft_qkv_beta_kl_0.05  # keeps this setting's runs apart from the base's
