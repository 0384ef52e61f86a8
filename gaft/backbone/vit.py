"""DINOv2 Vision Transformer as a plain ``nn.Module`` (docs/method.md §5).

Submodule names follow the original DINOv2 release (``cls_token``, ``pos_embed``, ``mask_token``,
``patch_embed.proj``, ``blocks.N.{norm1,attn.qkv,attn.proj,ls1.gamma,norm2,mlp.fc1,mlp.fc2,ls2.gamma}``,
``norm``; ``register_tokens`` in register models), so a release state dict loads without renaming. The
forward runs fused attention (``F.scaled_dot_product_attention``) unless the per-block attention
probabilities are asked for, in which case each block computes its softmax once, uses it for the output
and returns its head mean.

VPT-style prompts enter through one hook: an optional ``prompt_provider`` module called before every
block ``l`` as ``prompt_provider(l, tokens [B, N, D]) -> [B, n, D] | None``. Its tokens replace the
previous block's prompt tokens right after CLS; ``None`` means no prompts in that block.

Register models (``dinov2_vits14_reg``: 4 registers) put their register tokens right after CLS, as the
release does; they take no position embedding. The token order is CLS, prompts, registers, patches, and
every token before the first patch counts in ``num_prefix_tokens``.

``pos_embed`` holds the grid the weights store (``pos_embed_grid``: 37×37 in the release, the working
grid of a random backbone); every input grid takes :meth:`VisionTransformer.pos_embed_for`, resampled
from that grid by the weights format's rule and cached per grid (:mod:`gaft.backbone.pos_embed`).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from gaft.backbone.pos_embed import (
    POS_EMBED_INTERPOLATIONS,
    RELEASE_INTERPOLATE_OFFSET,
    PosEmbedCache,
    resize_pos_embed,
    square_grid,
)

__all__ = [
    "POS_EMBED_INTERPOLATIONS",
    "RELEASE_INTERPOLATE_OFFSET",
    "BackboneOutput",
    "VisionTransformer",
    "resize_pos_embed",
]


@dataclass
class BackboneOutput:
    """What the backbone returns.

    Attributes:
        cls: final-normed CLS token, ``[B, D]``.
        patches: final-normed patch tokens, ``[B, P, D]`` in row-major grid order.
        attentions: per block, the head-averaged softmax attention ``[B, N, N]`` (differentiable),
            or ``None`` when the forward ran without ``return_attention``.
        num_prefix_tokens: tokens before the first patch (1 CLS + prompt tokens of the last block +
            register tokens).
    """

    cls: Tensor
    patches: Tensor
    attentions: list[Tensor] | None
    num_prefix_tokens: int


class PatchEmbed(nn.Module):
    """Non-overlapping patches → tokens with one strided convolution."""

    def __init__(self, patch_size: int, in_chans: int, embed_dim: int) -> None:
        super().__init__()
        self.patch_size = patch_size
        self.proj = nn.Conv2d(in_chans, embed_dim, kernel_size=patch_size, stride=patch_size)

    def forward(self, x: Tensor) -> Tensor:
        return self.proj(x).flatten(2).transpose(1, 2)  # [B, P, D]


class LayerScale(nn.Module):
    """Per-channel residual scale (``ls1`` / ``ls2``)."""

    def __init__(self, dim: int, init: float) -> None:
        super().__init__()
        self.gamma = nn.Parameter(torch.full((dim,), float(init)))

    def forward(self, x: Tensor) -> Tensor:
        return x * self.gamma


class Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: Tensor) -> Tensor:
        return self.fc2(self.act(self.fc1(x)))


class Attention(nn.Module):
    """Multi-head self-attention with a fused ``qkv`` projection (q, k, v stacked in that order)."""

    def __init__(self, dim: int, num_heads: int) -> None:
        super().__init__()
        if dim % num_heads:
            raise ValueError(f"embed_dim {dim} is not divisible by num_heads {num_heads}")
        self.num_heads = num_heads
        self.scale = (dim // num_heads) ** -0.5
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: Tensor, return_attention: bool = False) -> tuple[Tensor, Tensor | None]:
        B, N, D = x.shape
        qkv = self.qkv(x).reshape(B, N, 3, self.num_heads, D // self.num_heads).permute(2, 0, 3, 1, 4)
        q, k, v = qkv.unbind(0)  # each [B, heads, N, hd]
        if return_attention:
            # one softmax per block serves both the output and the rollout
            probs = torch.softmax((q * self.scale) @ k.transpose(-2, -1), dim=-1)  # [B, heads, N, N]
            out = probs @ v
            attn = probs.mean(dim=1)  # [B, N, N]
        else:
            out = F.scaled_dot_product_attention(q, k, v)
            attn = None
        out = out.transpose(1, 2).reshape(B, N, D)
        return self.proj(out), attn


class Block(nn.Module):
    """Pre-norm transformer block with LayerScale on both residual branches."""

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float, layerscale_init: float, eps: float) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=eps)
        self.attn = Attention(dim, num_heads)
        self.ls1 = LayerScale(dim, layerscale_init)
        self.norm2 = nn.LayerNorm(dim, eps=eps)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))
        self.ls2 = LayerScale(dim, layerscale_init)

    def forward(self, x: Tensor, return_attention: bool = False) -> tuple[Tensor, Tensor | None]:
        y, attn = self.attn(self.norm1(x), return_attention)
        x = x + self.ls1(y)
        x = x + self.ls2(self.mlp(self.norm2(x)))
        return x, attn


class VisionTransformer(nn.Module):
    """DINOv2 ViT, optionally with register tokens. Defaults are ViT-S/14 at 224 px (16×16 patches, 257 tokens).

    Args:
        img_size: working input size (any multiple of the patch runs; see :meth:`pos_embed_for`).
        patch_size, embed_dim, depth, num_heads, mlp_ratio: architecture.
        layerscale_init: initial LayerScale value (DINOv2 trains with 1e-5).
        eps: LayerNorm epsilon.
        num_register_tokens: register tokens after CLS (4 in the release's ``_reg`` models).
        pos_embed_interpolation, pos_embed_antialias: how the stored position grid is resampled for an
            input grid other than its own (see :func:`resize_pos_embed`), the weights format's rule.
        pos_embed_grid: the stored position grid (rows, cols), the weights' own (37×37 in the release);
            ``None`` = the working grid of ``img_size``.
    """

    def __init__(
        self,
        img_size: int = 224,
        patch_size: int = 14,
        embed_dim: int = 384,
        depth: int = 12,
        num_heads: int = 6,
        mlp_ratio: float = 4.0,
        layerscale_init: float = 1e-5,
        eps: float = 1e-6,
        num_register_tokens: int = 0,
        pos_embed_interpolation: str = "size",
        pos_embed_antialias: bool = False,
        pos_embed_grid: tuple[int, int] | list[int] | None = None,
    ) -> None:
        super().__init__()
        if img_size % patch_size:
            raise ValueError(f"img_size {img_size} is not a multiple of patch_size {patch_size}")
        if pos_embed_interpolation not in POS_EMBED_INTERPOLATIONS:
            raise ValueError(
                f"unknown pos_embed_interpolation {pos_embed_interpolation!r}; expected one of "
                f"{', '.join(POS_EMBED_INTERPOLATIONS)}"
            )
        if num_register_tokens < 0:
            raise ValueError(f"num_register_tokens must be >= 0, got {num_register_tokens}")
        self.img_size = img_size
        self.patch_size = patch_size
        self.embed_dim = embed_dim
        self.depth = depth
        self.num_heads = num_heads
        self.num_register_tokens = int(num_register_tokens)
        self.pos_embed_interpolation = pos_embed_interpolation
        self.pos_embed_antialias = bool(pos_embed_antialias)
        side = img_size // patch_size
        self._grid = (side, side)
        self._pos_grid = (side, side) if pos_embed_grid is None else (int(pos_embed_grid[0]), int(pos_embed_grid[1]))
        self._pos_cache = PosEmbedCache()
        self.fixed_grid: tuple[int, int] | None = None  # set by fix_grid: other input grids are refused

        self.cls_token = nn.Parameter(torch.zeros(1, 1, embed_dim))
        self.pos_embed = nn.Parameter(torch.zeros(1, 1 + self._pos_grid[0] * self._pos_grid[1], embed_dim))
        # registers take no position embedding; absent (not empty) without registers, as in the release
        self.register_tokens = (
            nn.Parameter(torch.zeros(1, num_register_tokens, embed_dim)) if num_register_tokens else None
        )
        self.mask_token = nn.Parameter(torch.zeros(1, embed_dim))  # unused here; kept so release weights load
        self.patch_embed = PatchEmbed(patch_size, 3, embed_dim)
        self.blocks = nn.ModuleList(
            [Block(embed_dim, num_heads, mlp_ratio, layerscale_init, eps) for _ in range(depth)]
        )
        self.norm = nn.LayerNorm(embed_dim, eps=eps)
        self.prompt_provider: nn.Module | None = None
        self._init_weights()

    def _init_weights(self) -> None:
        # DINOv2's own initialisation (timm ViT style)
        nn.init.trunc_normal_(self.pos_embed, std=0.02)
        nn.init.normal_(self.cls_token, std=1e-6)
        if self.register_tokens is not None:
            nn.init.normal_(self.register_tokens, std=1e-6)
        for module in self.modules():
            if isinstance(module, nn.Linear):
                nn.init.trunc_normal_(module.weight, std=0.02)
                nn.init.zeros_(module.bias)

    @property
    def grid_size(self) -> tuple[int, int]:
        """Patch grid (rows, cols) at the working image size."""
        return self._grid

    @property
    def pos_embed_grid(self) -> tuple[int, int]:
        """Grid (rows, cols) of the stored position embedding: the weights' own, resampled per input grid."""
        return self._pos_grid

    def pos_embed_for(self, rows: int, cols: int) -> Tensor:
        """Position embedding ``[1, 1 + rows*cols, D]`` for a patch grid, resampled from the stored grid.

        The rule is the weights format's (``pos_embed_interpolation``, ``pos_embed_antialias``); the result
        is cached per grid while the stored embedding is unchanged, and differentiable when it must be.
        A fixed-size export (ONNX, bundles) takes its grid's embedding from here.
        """
        return self._pos_cache.get(self.pos_embed, (int(rows), int(cols)), self._pos_grid,
                                   self.pos_embed_interpolation, self.pos_embed_antialias)

    def fix_grid(self, grid: tuple[int, int] | None) -> None:
        """Accept inputs of this patch grid only (``None``: any); another size is refused, never run silently.

        A fixed-size graph (ONNX) is traced at one grid: the embedding it bakes in is that grid's.
        """
        self.fixed_grid = None if grid is None else (int(grid[0]), int(grid[1]))

    def _apply(self, fn, *args, **kwargs):  # .to(), .half(), .cuda(): the cached grids follow the parameters
        self._pos_cache.clear()
        return super()._apply(fn, *args, **kwargs)

    def _load_from_state_dict(self, state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys,
                              error_msgs) -> None:
        """A stored position grid of another size is adopted (an older file saved at its working grid)."""
        self._pos_cache.clear()
        incoming = state_dict.get(prefix + "pos_embed")
        if (isinstance(incoming, Tensor) and incoming.ndim == 3 and incoming.shape != self.pos_embed.shape
                and incoming.shape[-1] == self.embed_dim and square_grid(incoming.shape[1] - 1) is not None):
            self._pos_grid = square_grid(incoming.shape[1] - 1)
            old = self.pos_embed
            self.pos_embed = nn.Parameter(old.new_empty(incoming.shape), requires_grad=old.requires_grad)
        super()._load_from_state_dict(state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys,
                                      error_msgs)

    @property
    def num_patches(self) -> int:
        return self._grid[0] * self._grid[1]

    @property
    def num_prefix_tokens(self) -> int:
        """Tokens before the first patch without prompts: CLS + registers."""
        return 1 + self.num_register_tokens

    def prepare_tokens(self, x: Tensor) -> Tensor:
        """Images ``[B, 3, H, W]`` → CLS, registers and patch tokens, ``[B, 1 + R + P, D]``.

        The position embedding is added to CLS and the patches before the registers go in (the release's
        order), so registers carry none.
        """
        if x.ndim != 4 or x.shape[1] != 3:
            raise ValueError(f"expected images [B, 3, H, W], got shape {tuple(x.shape)}")
        H, W = x.shape[-2:]
        if H % self.patch_size or W % self.patch_size:
            raise ValueError(f"input {H}x{W} is not a multiple of the patch size {self.patch_size}")
        grid = (H // self.patch_size, W // self.patch_size)
        if self.fixed_grid is not None and grid != self.fixed_grid:
            rows, cols = self.fixed_grid
            raise ValueError(f"this backbone is fixed to a {rows}x{cols} patch grid ({rows * self.patch_size}x"
                             f"{cols * self.patch_size} px); got {H}x{W}: resize the input to that size")
        pos = self.pos_embed_for(*grid)
        patches = self.patch_embed(x)
        cls = self.cls_token.expand(x.shape[0], -1, -1)
        tokens = torch.cat([cls, patches], dim=1) + pos
        if self.register_tokens is None:
            return tokens
        registers = self.register_tokens.expand(x.shape[0], -1, -1)
        return torch.cat([tokens[:, :1], registers, tokens[:, 1:]], dim=1)

    def forward(self, x: Tensor, return_attention: bool = False) -> BackboneOutput:
        """Run the backbone on normalised images ``x [B, 3, H, W]``.

        With ``return_attention`` every block returns its head-averaged attention (for rollout);
        without it the fused attention kernel runs and nothing ``N×N`` is kept.
        """
        tokens = self.prepare_tokens(x)  # [B, 1 + R + P, D]
        num_prompts = 0
        attentions: list[Tensor] | None = [] if return_attention else None
        for index, block in enumerate(self.blocks):
            if self.prompt_provider is not None:
                prompts = self.prompt_provider(index, tokens)  # [B, n, D] or None
                if prompts is not None or num_prompts:
                    parts = [tokens[:, :1]] + ([prompts] if prompts is not None else [])
                    tokens = torch.cat([*parts, tokens[:, 1 + num_prompts :]], dim=1)
                    num_prompts = 0 if prompts is None else prompts.shape[1]
            tokens, attn = block(tokens, return_attention)
            if attentions is not None:
                attentions.append(attn)
        tokens = self.norm(tokens)
        prefix = 1 + num_prompts + self.num_register_tokens
        return BackboneOutput(
            cls=tokens[:, 0], patches=tokens[:, prefix:], attentions=attentions, num_prefix_tokens=prefix
        )

