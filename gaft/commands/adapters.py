"""Every registered adapter (plugins included) with its trainable parameter count on a backbone preset;
LoRA adapters to and from Hugging Face peft folders.

    gaft adapters --backbone dinov2_vits14 --img_size 224
    gaft adapters export-peft runs/gaft/qkv_mlp/adapter.safetensors --out peft/qkv_mlp
    gaft adapters import-peft peft/qkv_mlp --out adapters/from_peft.safetensors --backbone.weights FILE

``export-peft`` writes ``adapter_config.json`` + ``adapter_model.safetensors`` in the module names of
transformers' ``Dinov2Model`` (gaft's fused qkv split into query/key/value), so that
``peft.PeftModel.from_pretrained(Dinov2Model.from_pretrained(...), DIR)`` computes gaft's features;
``import-peft`` turns a peft LoRA folder on Dinov2Model into a gaft adapter file for ``--backbone``.
VPT and AdaptFormer have no peft form and are refused.
"""

from __future__ import annotations

HELP = "list adapters with their trainable parameters; export-peft / import-peft: LoRA to and from peft folders"


def add_arguments(parser) -> None:
    from typing import Literal

    from gaft.backbone import BackboneConfig
    from gaft.commands import new_parser

    parser.add_function_arguments(adapter_table, nested_key=None)
    verbs = parser.add_subcommands(dest="verb", required=False)
    export = new_parser("gaft adapters export-peft", "a gaft LoRA adapter file → a peft folder on Dinov2Model")
    export.add_argument("adapter", type=str, help="gaft adapter file (.safetensors, its .json beside it)")
    export.add_argument("--out", type=str, required=True, help="folder for adapter_config.json and the weights")
    export.add_argument("--naming", type=Literal["auto", "proj", "query"], default="auto",
                        help="Dinov2Model's attention names: proj (transformers >= 5: q_proj ...), query "
                             "(earlier: attention.attention.query ...), auto (the installed transformers')")
    verbs.add_subcommand("export-peft", export, help="a gaft LoRA adapter → a peft LoRA folder")
    imp = new_parser("gaft adapters import-peft", "a peft LoRA folder on Dinov2Model → a gaft adapter file")
    imp.add_argument("folder", type=str, help="peft folder (adapter_config.json, adapter_model.safetensors)")
    imp.add_argument("--out", type=str, required=True, help="gaft adapter file to write (.safetensors)")
    imp.add_class_arguments(BackboneConfig, "backbone", help="the backbone the adapter is for (its weights)")
    verbs.add_subcommand("import-peft", imp, help="a peft LoRA folder → a gaft adapter file")


def adapter_table(backbone: str = "dinov2_vits14", img_size: int = 224) -> list[tuple[str, str, str, str]]:
    """Rows ``(name, exact count, millions, origin)``; the backbone is built on the meta device (no memory).

    Args:
        backbone: backbone preset.
        img_size: working image size in pixels.
    """
    from gaft.adapters import ADAPTERS
    from gaft.backbone import build_backbone

    rows = []
    for name in ADAPTERS.names():
        model = build_backbone(backbone, img_size=img_size, device="meta")
        try:
            count = ADAPTERS.build(name).inject(model).num_parameters()
            exact, millions = f"{count:,}", f"{count / 1e6:.2f}M"
        except Exception as exc:  # a plugin that does not fit this backbone must not hide the others
            exact, millions = "n/a", f"({type(exc).__name__}: {exc})"
        rows.append((name, exact, millions, ADAPTERS.origin(name)))
    return rows


def run(args) -> int:
    import sys

    from gaft.backbone import PRESETS

    verb = getattr(args, "verb", None)
    if verb == "export-peft":
        from gaft.adapters.peft import export_peft

        options = args["export-peft"]
        out = export_peft(options.adapter, options.out, options.naming)
        print(f"peft LoRA folder {out}: adapter_config.json, adapter_model.safetensors (Dinov2Model names)")
        return 0
    if verb == "import-peft":
        from gaft.adapters.peft import import_peft

        options = args["import-peft"]
        out = import_peft(options.folder, options.out, options.backbone)
        print(f"gaft adapter {out} (and {out.with_suffix('.json').name}) from the peft folder {options.folder}")
        return 0
    if args.backbone not in PRESETS:
        known = ", ".join(sorted(PRESETS))
        print(f"gaft adapters: unknown backbone {args.backbone!r}; known: {known}", file=sys.stderr)
        return 2
    rows = adapter_table(args.backbone, args.img_size)
    header = ("adapter", "trainable params", "millions", "origin")
    widths = [max(len(row[i]) for row in [header, *rows]) for i in range(4)]
    print(f"adapters on {args.backbone} at {args.img_size} px (backbone frozen):")
    for i, row in enumerate([header, *rows]):
        name, exact, millions, origin = row
        print(f"  {name:<{widths[0]}}  {exact:>{widths[1]}}  {millions:>{widths[2]}}  {origin}")
        if i == 0:
            print("  " + "  ".join("-" * w for w in widths))
    return 0
