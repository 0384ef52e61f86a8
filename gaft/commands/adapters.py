"""Every registered adapter (plugins included) with its trainable parameter count on a backbone preset.

    gaft adapters --backbone dinov2_vits14 --img_size 224
"""

from __future__ import annotations

HELP = "list registered adapters (plugins included) with their trainable parameters on a backbone"


def add_arguments(parser) -> None:
    parser.add_function_arguments(adapter_table, nested_key=None)


def adapter_table(backbone: str = "dinov2_vits14", img_size: int = 224) -> list[tuple[str, str, str, str]]:
    """Rows ``(name, exact count, millions, origin)``; the backbone is built on the meta device (no memory).

    Args:
        backbone: backbone preset.
        img_size: working image size in pixels.
    """
    from gaft.backbone import build_backbone
    from gaft.registry import ADAPTERS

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
