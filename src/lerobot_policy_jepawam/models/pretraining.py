"""V-JEPA's own self-supervised objective at toy scale, for a stand-in encoder (`jepawam-pretrain-encoder`).

Where V-JEPA 2.1's weights cannot be downloaded (the CPU quickstart), a random ViT's tokens say little about where
the block and the target are. This trains the stand-in the way V-JEPA 2 / 2.1 train theirs, on a LeRobotDataset's
camera frames (each view a sample):

    clip (O_t) or (O_t, O_t+δ) ──encoder, visible tokens only──> context ──predictor + mask tokens──> Ŷ ─┐
    same clip ──EMA target encoder, every token──> layer_norm ──────────────────────── L1 (all tokens) ──┘

- Both of the encoder's paths train: 1-frame clips through the image patch embedding (Z_t) and 2-frame clips
  through the tubelet (the joint target), as V-JEPA 2.1 trains images and videos together.
- Multi-block masking: a few random rectangles of the patch grid, the same through time, are hidden; the context
  encoder sees the rest. Per batch every sample keeps the same number of visible tokens (the smallest), as
  V-JEPA's mask collator does.
- The loss covers masked and context tokens alike (V-JEPA 2.1's dense predictive loss). At this size the target is
  the last layer's output (V-JEPA 2.1 ViT-L/G concatenate four levels; a 2-block stand-in has one to give).
"""

import copy
import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from lerobot_policy_jepawam.models.vjepa import RoPE3D, VJEPABlock, build_encoder, preprocess


class MaskedPredictor(nn.Module):
    """The narrow predictor: context tokens at their positions, a learnt mask token at every hidden one, a few
    RoPE blocks, and a projection back to the encoder's width."""

    def __init__(self, encoder_dim: int, dim: int, depth: int, heads: int, pretrained_grid: int):
        super().__init__()
        self.embed = nn.Linear(encoder_dim, dim)
        self.mask_token = nn.Parameter(torch.zeros(1, 1, dim))
        self.img_mod_embed = nn.Parameter(torch.zeros(1, 1, dim))
        self.video_mod_embed = nn.Parameter(torch.zeros(1, 1, dim))
        self.blocks = nn.ModuleList(VJEPABlock(dim, heads, 4 * dim) for _ in range(depth))
        self.rope = RoPE3D(dim // heads, pretrained_grid)
        self.norm = nn.LayerNorm(dim, eps=1e-6)
        self.proj = nn.Linear(dim, encoder_dim)
        nn.init.trunc_normal_(self.mask_token, std=0.02)

    def forward(self, context: Tensor, keep: Tensor, grid: tuple[int, int, int]) -> Tensor:
        b, _, dim = context.shape[0], context.shape[1], self.mask_token.shape[-1]
        x = self.mask_token.expand(b, math.prod(grid), dim).clone()
        x = x.scatter(1, keep[..., None].expand(-1, -1, dim), self.embed(context))
        x = x + (self.img_mod_embed if grid[0] == 1 else self.video_mod_embed)
        cos, sin = self.rope.angles(*grid, context.device)
        for block in self.blocks:
            x = block(x, cos, sin)
        return self.proj(self.norm(x))


def block_masks(batch: int, rows: int, cols: int, blocks: int, scale: tuple[float, float],
                generator: torch.Generator) -> Tensor:
    """(batch, rows * cols) bool, True = hidden: the union of `blocks` random rectangles per sample, each covering a
    `scale` share of the grid at an aspect ratio in [3/4, 4/3]."""
    hidden = torch.zeros(batch, rows, cols, dtype=torch.bool)
    for i in range(batch):
        for _ in range(blocks):
            area = rows * cols * (scale[0] + (scale[1] - scale[0]) * torch.rand((), generator=generator).item())
            aspect = math.exp(math.log(3 / 4) + math.log(16 / 9) * torch.rand((), generator=generator).item())
            h = min(rows, max(1, round(math.sqrt(area * aspect))))
            w = min(cols, max(1, round(math.sqrt(area / aspect))))
            top = int(torch.randint(rows - h + 1, (), generator=generator))
            left = int(torch.randint(cols - w + 1, (), generator=generator))
            hidden[i, top:top + h, left:left + w] = True
    return hidden.flatten(1)


def visible_indices(hidden: Tensor, generator: torch.Generator) -> Tensor:
    """(B, K) indices of visible tokens, K the smallest visible count in the batch (random ones dropped)."""
    k = int((~hidden).sum(1).min())
    if k == 0:
        raise ValueError("a mask hid every token: lower `mask_blocks` or `mask_block_scale`")
    noise = torch.rand(hidden.shape, generator=generator) + hidden.float()  # hidden tokens sort last
    return noise.argsort(1)[:, :k].sort(1).values


class Pretrainer(nn.Module):
    """The encoder being pretrained, its EMA target and the masked predictor, in V-JEPA's checkpoint layout."""

    def __init__(self, vjepa_preset: str, predictor_dim: int, predictor_depth: int, predictor_heads: int,
                 mask_blocks: int, mask_block_scale: tuple[float, float]):
        super().__init__()
        self.mask_blocks, self.mask_block_scale = mask_blocks, mask_block_scale
        self.encoder = build_encoder(vjepa_preset)
        self.target_encoder = copy.deepcopy(self.encoder).requires_grad_(False)
        spec = self.encoder.spec
        self.predictor = MaskedPredictor(spec.embed_dim, predictor_dim, predictor_depth, predictor_heads,
                                         spec.pretrained_grid)

    def loss(self, clips: Tensor, generator: torch.Generator) -> Tensor:
        """clips (B, 3, T, S, S), ImageNet-normalised -> the dense L1 between prediction and EMA target."""
        with torch.no_grad():
            target = self.target_encoder(clips)
            target = F.layer_norm(target, target.shape[-1:])
        _, grid = self.encoder.embed(clips[:1])
        hidden = block_masks(clips.shape[0], grid[1], grid[2], self.mask_blocks, self.mask_block_scale, generator)
        keep = visible_indices(hidden, generator).to(clips.device)
        prediction = self.predictor(self.encoder(clips, keep=keep), keep, grid)
        return (prediction - target).abs().mean()

    @torch.no_grad()
    def update_target(self, momentum: float) -> None:
        for ema, online in zip(self.target_encoder.parameters(), self.encoder.parameters(), strict=True):
            ema.lerp_(online, 1 - momentum)


def clip_pair(frames: Tensor, size: int) -> tuple[Tensor, Tensor]:
    """(B, V, 2, 3, H, W) frames t and t+δ in [0, 1] -> image clips (B*V, 3, 1, S, S) and 2-frame clips
    (B*V, 3, 2, S, S), preprocessed as the policy does."""
    pixels = preprocess(frames.flatten(0, 1), size)  # (B*V, 2, 3, S, S)
    return pixels[:, :1].transpose(1, 2), pixels.transpose(1, 2)
