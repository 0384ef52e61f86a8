# Table 3 ablation "Rank, QKV/RANSAC, beta_kl=0.05" = 32: stacked on configs/gaft/qkv.yaml (GAFT QKV, RANSAC
# prior, r = 32, beta_kl = 0.05), it sets the LoRA rank model.adapter.init_args.r and names the run
# gaft_qkv_rank_32; every other value comes from qkv.yaml.
#
#   gaft fit --config configs/gaft/qkv.yaml --config configs/ablations/rank_32.yaml \
#            --data.root TRAVERSAL_DIR --model.backbone.weights FILE --seed_everything 0
#   gaft test --config configs/probe/gaft.yaml --data.root HAZARD_DIR --model.backbone.weights FILE \
#            --model.adapter runs/gaft_qkv_rank_32/version_0/checkpoints/best.adapter.safetensors \
#            --model.run 0 --model.method gaft_qkv \
#            --model.out_dir 'runs/probe/{method}_rank_32/run{run}'
model:
  init_args:
    ablation: {group: rank, setting: "32"}  # recorded in the adapter files; gaft test reads it
    adapter:
      init_args:
        r: 32
trainer:
  logger:
    init_args:
      name: gaft_qkv_rank_32  # keeps this setting's runs apart from the base's
