"""The GAFT paper's reported figures, shown beside ours in reports (docs/method.md §11).

Values are transcribed from the paper's Tables 1-3 and its text (paired ΔF2, within-run SD). They are
keyed by gaft's method names; Table 3 rows are keyed by (method, group, setting).
"""

from __future__ import annotations

from dataclasses import dataclass

# display names of the paper's rows, in the paper's order
DISPLAY_NAMES = {
    "frozen_rollout": "Frozen DINOv2",
    "frozen_cls": "Frozen DINOv2 (CLS)",
    "frozen_mean": "Frozen DINOv2 (mean patch)",
    "sup_lora_qkv": "Sup-LoRA QKV",
    "sup_lora_qkv_mlp": "Sup-LoRA QKV+MLP",
    "vpt_deep": "VPT",
    "adaptformer": "AdaptFormer",
    "gaft_qkv": "GAFT QKV",
    "gaft_qkv_mlp": "GAFT QKV+MLP",
}
METHOD_ORDER = tuple(DISPLAY_NAMES)

# figure labels: the paper's Figure 2 abbreviates Sup-LoRA as "Sup"
SHORT_NAMES = {
    "frozen_rollout": "Frozen",
    "frozen_cls": "Frozen CLS",
    "frozen_mean": "Frozen mean",
    "sup_lora_qkv": "Sup QKV",
    "sup_lora_qkv_mlp": "Sup QKV+MLP",
    "vpt_deep": "VPT",
    "adaptformer": "AdaptFormer",
    "gaft_qkv": "GAFT QKV",
    "gaft_qkv_mlp": "GAFT QKV+MLP",
}

GROUP_NAMES = {
    "pooling": "Frozen pooling",
    "beta_kl": "β_kl, QKV/RANSAC",
    "rank": "Rank, QKV/RANSAC, β_kl=0.05",
    "alpha": "LoRA α reading, QKV/RANSAC, r=32",  # gaft's own row (docs/method.md §14 D7.1), not in the paper
    "prior": "Prior variant",
}


@dataclass(frozen=True)
class Table1Row:
    adapter_params: str
    f2: float
    recall: float
    precision: float


# Table 1 (adapted methods: mean over ten Stage-1 seeds)
TABLE1 = {
    "stratified_random": Table1Row("—", 0.042, 0.042, 0.042),
    "frozen_rollout": Table1Row("none", 0.0607, 0.050, 0.650),
    "sup_lora_qkv": Table1Row("0.59M", 0.0039, 0.003, 0.069),
    "sup_lora_qkv_mlp": Table1Row("2.06M", 0.0138, 0.012, 0.119),
    "vpt_deep": Table1Row("0.05M", 0.0123, 0.012, 0.086),
    "adaptformer": Table1Row("0.60M", 0.0282, 0.035, 0.167),
    "gaft_qkv": Table1Row("0.59M", 0.2695, 0.239, 0.679),
    "gaft_qkv_mlp": Table1Row("2.06M", 0.3757, 0.358, 0.749),
}

# within-run SD of F2 over 50 repetitions, averaged over ten adapters (text of §Main Results)
WITHIN_RUN_SD = {"gaft_qkv": 0.0575, "gaft_qkv_mlp": 0.0536}

# the best single Stage 1 run's repeated-LOSO F2 (abstract: "the best-performing GAFT model achieves 0.570")
BEST_RUN_F2 = {"gaft_qkv_mlp": 0.570}


@dataclass(frozen=True)
class Table2Row:
    inner_cv_f2: float
    outer_train_f2: float
    loso_f2: float


# Table 2: supervised PEFT, within-scenario fit vs cross-scenario transfer
TABLE2 = {
    "sup_lora_qkv": Table2Row(0.944, 0.975, 0.0039),
    "sup_lora_qkv_mlp": Table2Row(0.952, 0.987, 0.0138),
    "vpt_deep": Table2Row(0.853, 0.922, 0.0123),
    "adaptformer": Table2Row(0.832, 0.860, 0.0282),
}
# the paper gives only ranges over the four supervised PEFT methods for these two columns
TABLE2_RANGES = {"predicted_positive_pct": (0.05, 1.51), "zero_recall_pct": (70.2, 90.2)}

# Table 3: (method, group, setting) -> (mean, SD); frozen over 50 repetitions, GAFT over five seeds
TABLE3 = {
    ("frozen_cls", "pooling", "cls"): (0.0095, 0.0170),
    ("frozen_mean", "pooling", "mean"): (0.0588, 0.0356),
    ("frozen_rollout", "pooling", "rollout"): (0.0607, 0.0209),
    ("gaft_qkv", "beta_kl", "0.001"): (0.0596, 0.0624),
    ("gaft_qkv", "beta_kl", "0.005"): (0.0895, 0.0914),
    ("gaft_qkv", "beta_kl", "0.01"): (0.0529, 0.0118),
    ("gaft_qkv", "beta_kl", "0.05"): (0.2587, 0.1535),
    ("gaft_qkv", "rank", "8"): (0.0763, 0.0527),
    ("gaft_qkv", "rank", "16"): (0.2369, 0.0238),
    ("gaft_qkv", "rank", "32"): (0.2587, 0.1535),
}

# paired ΔF2 of GAFT QKV+MLP vs another method: (estimate, 95% low, 95% high)
PAIRED_DELTA_F2 = {
    ("gaft_qkv_mlp", "frozen_rollout"): (0.3150, 0.2350, 0.3904),
    ("gaft_qkv_mlp", "sup_lora_qkv_mlp"): (0.3619, 0.2865, 0.4284),
    ("gaft_qkv_mlp", "gaft_qkv"): (0.1062, -0.0073, 0.2118),
}


def setting_key(setting: str | None) -> str | None:
    """Normalised ablation setting, so that "0.050", "0.05" and "5e-2" match, and "r=8" matches "8"."""
    if setting is None:
        return None
    text = str(setting).strip().lower()
    for prefix in ("r=", "rank=", "beta_kl=", "β_kl="):
        if text.startswith(prefix):
            text = text[len(prefix) :]
    if text in ("mean_patch", "mean patch"):
        return "mean"
    try:
        return repr(float(text))
    except ValueError:
        return text


def table3_value(method: str, group: str, setting: str | None) -> tuple[float, float] | None:
    """The paper's Table 3 (mean, SD) of one row, or None where the paper has none."""
    wanted = (method, group, setting_key(setting))
    for (m, g, s), value in TABLE3.items():
        if (m, g, setting_key(s)) == wanted:
            return value
    return None


DINOV2 = "DINOv2"


def display_name(method: str, backbone: str = DINOV2) -> str:
    """The paper's name of a method, or the method name itself.

    ``backbone`` says what the backbone is when it is not DINOv2 with its weights (``tiny ViT, random
    init``): it then replaces "DINOv2" in the name ("Frozen tiny ViT, random init"), so a report never
    calls another backbone DINOv2.
    """
    name = DISPLAY_NAMES.get(method, method)
    return name if backbone == DINOV2 else name.replace(DINOV2, backbone)


def short_name(method: str, backbone: str = DINOV2, runless: bool = False) -> str:
    """Figure 2's label of a method. A method evaluated without Stage 1 runs (``runless``: a frozen backbone,
    whatever the entry is called) on a backbone that is not DINOv2 says what that backbone is."""
    name = SHORT_NAMES.get(method, method)
    if backbone != DINOV2 and runless:
        name = f"{name} ({backbone})"
    return name
