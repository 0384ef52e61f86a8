"""docs/method.md §8: ``bf16-mixed`` on a GPU, fp32 on the CPU, so that one config file serves both."""

from __future__ import annotations

import torch
from lightning.pytorch.utilities import rank_zero_info


def effective_precision(precision: str | int | None, accelerator: str | None = "auto", announce: bool = True):
    """The Trainer precision to use: ``bf16-mixed`` becomes ``32-true`` when no GPU will be used."""
    if precision != "bf16-mixed":
        return precision
    if accelerator == "cpu" or (accelerator in ("auto", None) and not torch.cuda.is_available()):
        if announce:
            rank_zero_info("gaft: no GPU in use, so trainer.precision bf16-mixed runs as 32-true (fp32)")
        return "32-true"
    return precision
