# GAFT QKV for the demo, stacked on configs/gaft/demo.yaml (which is QKV+MLP): the same tiny backbone and
# schedule, LoRA on attn.qkv only.
#
#   gaft fit --config configs/gaft/demo.yaml --config configs/gaft/demo_qkv.yaml
model:
  init_args:
    adapter:
      class_path: gaft.adapters.lora_qkv.LoRAQKV
      init_args:
        r: 8
        alpha: 0.5
        alpha_mode: absolute
        targets: [attn.qkv]
trainer:
  logger:
    init_args:
      name: gaft_demo_qkv
