"""Latent transition prediction (paper §3.2): G_phi maps the predictor's hidden states at the visual
positions back to V-JEPA space, where they are compared patch by patch with the transition target.

`IRepaHead` is the paper's "iREPA align." ablation (Singh et al., 2025, "What matters for Representation
Alignment"): a convolution over each view's token grid instead of the token-wise MLP, and a target normalised
over that grid, which removes what all of a view's patches share and keeps how they differ."""

import torch.nn.functional as F
from torch import Tensor, nn

from lerobot_policy_jepawam.models.vjepa import MLP


class TransitionHead(MLP):
    """Token-wise MLP d_llm -> hidden -> d_vjepa with GELU (896 -> 2048 -> 1024 in the paper)."""

    def __init__(self, in_dim: int, hidden_dim: int, out_dim: int):
        super().__init__(in_dim, hidden_dim, out_dim)
        for layer in (self.fc1, self.fc2):
            nn.init.xavier_uniform_(layer.weight)
            nn.init.zeros_(layer.bias)

    def loss(self, hidden: Tensor, target: Tensor) -> Tensor:
        return patch_cosine_distance(self(hidden), target)


class IRepaHead(nn.Module):
    """One 3x3 convolution d_llm -> d_vjepa over each view's grid x grid token map (zero-padded at its border)."""

    def __init__(self, in_dim: int, out_dim: int, grid: int):
        super().__init__()
        self.grid = grid
        self.conv = nn.Conv2d(in_dim, out_dim, kernel_size=3, padding=1)
        nn.init.xavier_uniform_(self.conv.weight)
        nn.init.zeros_(self.conv.bias)

    def forward(self, hidden: Tensor) -> Tensor:
        """(B, V * grid², d_llm), views one after the other, row-major patches -> (B, V * grid², d_vjepa)."""
        b, n, d = hidden.shape
        maps = hidden.reshape(-1, self.grid, self.grid, d).permute(0, 3, 1, 2)  # (B * V, d, grid, grid)
        return self.conv(maps).permute(0, 2, 3, 1).reshape(b, n, -1)

    def loss(self, hidden: Tensor, target: Tensor) -> Tensor:
        return patch_cosine_distance(self(hidden), spatial_normalise(target, self.grid**2))


def spatial_normalise(target: Tensor, patches: int, eps: float = 1e-6) -> Tensor:
    """iREPA's target normalisation: per view and channel, zero mean and unit variance over the view's patches."""
    views = target.float().unflatten(1, (-1, patches))  # (B, V, N, D)
    mean, std = views.mean(2, keepdim=True), views.std(2, keepdim=True, correction=0)
    return ((views - mean) / (std + eps)).flatten(1, 2)


def build_transition_head(config, in_dim: int, out_dim: int, grid: int) -> nn.Module | None:
    """G_phi as `alignment` asks, or none for "V-JEPA only" (`transition_loss_weight` = 0), whose parameters
    would never receive a gradient."""
    if config.transition_loss_weight <= 0:
        return None
    if config.alignment == "irepa":
        return IRepaHead(in_dim, out_dim, grid)
    return TransitionHead(in_dim, config.transition_hidden_dim, out_dim)


def patch_cosine_distance(prediction: Tensor, target: Tensor, dim: int | None = None) -> Tensor:
    """L_wm: 1 - cos(Ŷ_n, Y_n) of (B, N, D) patches, averaged over batch and patches, or over `dim` only."""
    if prediction.shape != target.shape:
        raise ValueError(f"prediction {tuple(prediction.shape)} and target {tuple(target.shape)} differ in shape")
    return (1 - F.cosine_similarity(prediction.float(), target.float(), dim=-1)).mean(dim)
