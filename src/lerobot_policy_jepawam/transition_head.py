"""Latent transition prediction (paper §3.2): G_phi maps the predictor's hidden states at the visual
positions back to V-JEPA space, where they are compared patch by patch with the joint target."""

import torch.nn.functional as F
from torch import Tensor, nn


class TransitionHead(nn.Module):
    """Token-wise MLP d_llm -> hidden -> d_vjepa with GELU (896 -> 2048 -> 1024 in the paper)."""

    def __init__(self, in_dim: int, hidden_dim: int, out_dim: int):
        super().__init__()
        self.fc1 = nn.Linear(in_dim, hidden_dim)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden_dim, out_dim)
        for layer in (self.fc1, self.fc2):
            nn.init.xavier_uniform_(layer.weight)
            nn.init.zeros_(layer.bias)

    def forward(self, hidden: Tensor) -> Tensor:
        return self.fc2(self.act(self.fc1(hidden)))


def patch_cosine_distance(prediction: Tensor, target: Tensor) -> Tensor:
    """L_wm: mean over batch and patches of 1 - cos(Ŷ_n, Y_n); (B, N, D) -> scalar."""
    if prediction.shape != target.shape:
        raise ValueError(f"prediction {tuple(prediction.shape)} and target {tuple(target.shape)} differ in shape")
    return (1 - F.cosine_similarity(prediction.float(), target.float(), dim=-1)).mean()
