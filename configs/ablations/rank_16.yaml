# Table 3 ablation "Rank, QKV/RANSAC, beta_kl=0.05" = 16: stacked on configs/gaft/qkv.yaml (GAFT QKV, RANSAC
# prior, r = 32, beta_kl = 0.05), it sets the LoRA rank model.adapter.init_args.r and names the run
# gaft_qkv_rank_16; every other value comes from qkv.yaml.
#
#   gaft fit --config configs/gaft/qkv.yaml --config configs/ablations/rank_16.yaml \
#            --data.root TRAVERSAL_DIR --model.backbone.weights FILE --seed_everything 0
#   gaft test --config configs/probe/gaft.yaml --data.root HAZARD_DIR --model.backbone.weights FILE \
#            --model.adapter runs/gaft_qkv_rank_16/version_0/checkpoints/best.adapter.safetensors \
#            --model.run 0 --model.method gaft_qkv \
#            --model.out_dir 'runs/probe/{method}_rank_16/run{run}'
model:
  init_args:
    ablation: {group: rank, setting: "16"}  # recorded in the adapter files; gaft test reads it
    adapter:
      init_args:
        r: 16
trainer:
  logger:
    init_args:
      name: gaft_qkv_rank_16  # keeps this setting's runs apart from the base's
