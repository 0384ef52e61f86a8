# Table 3 ablation "LoRA α reading" = ratio: stacked on configs/gaft/qkv.yaml (GAFT QKV, RANSAC prior, r = 32,
# alpha = 0.5, beta_kl = 0.05), it reads the paper's "r = 32, alpha = 0.5" as Hu et al. and peft do: the update
# is scaled by alpha / r = 0.0156 instead of the absolute 0.5 of the base (docs/method.md §14 D7.1), about 32x
# smaller steps under Adam. It names the run gaft_qkv_alpha_ratio; every other value comes from qkv.yaml. Under
# this reading the scale also changes with the rank (alpha / 8 = 0.0625 at r = 8): stack a rank file after
# this one to vary both, as a ratio-reading rank ablation would.
#
#   gaft fit --config configs/gaft/qkv.yaml --config configs/ablations/alpha_ratio.yaml \
#            --data.root TRAVERSAL_DIR --model.backbone.weights FILE --seed_everything 0
#   gaft test --config configs/probe/gaft.yaml --data.root HAZARD_DIR --model.backbone.weights FILE \
#            --model.adapter runs/gaft_qkv_alpha_ratio/version_0/checkpoints/best.adapter.safetensors \
#            --model.run 0 --model.method gaft_qkv \
#            --model.out_dir 'runs/probe/{method}_alpha_ratio/run{run}'
model:
  init_args:
    ablation: {group: alpha, setting: "ratio"}  # recorded in the adapter files; gaft test reads it
    adapter:
      init_args:
        alpha_mode: ratio
trainer:
  logger:
    init_args:
      name: gaft_qkv_alpha_ratio  # keeps this setting's runs apart from the base's
