"""The spatial diagnostic of the joint target (paper appendix, "Spatial Diagnostic of the Joint Target").

For a held-out transition (O_t, O_t+δ), the patch-wise representation change r_p = 1 - cos(Y_joint,p, Y_control,p)
against a matched control in the same two-frame encoding mode, so that image-path and video-path differences do not
enter: the static current E_J(Stack(O_t, O_t)), and the two controls, the static future E_J(Stack(O_t+δ, O_t+δ))
and the static endpoint mean, the patch-wise mean of the two static encodings. Each map is correlated (Pearson, over
patches) with the absolute RGB change |O_t+δ - O_t|, averaged over channels and over each patch of the encoder's
input, and the median over transitions is reported.
"""

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from lerobot_policy_jepawam.diagnostics import bootstrap

CONTROLS = ("static_current", "static_future", "static_endpoint_mean")


def residual_maps(joint: Tensor, static_current: Tensor, static_future: Tensor) -> Tensor:
    """(B, N, D) token grids -> (B, len(CONTROLS), N): r_p of the joint target against each control."""
    controls = (static_current, static_future, (static_current + static_future) / 2)
    return torch.stack([1 - F.cosine_similarity(joint, control, dim=-1) for control in controls], 1)


def rgb_change(current: Tensor, future: Tensor, patch_size: int) -> Tensor:
    """(B, 3, S, S) frames in [0, 1] at the encoder's input size -> (B, N) mean |RGB change| per patch, in the
    encoder's raster order of patches."""
    change = (future - current).abs().mean(1, keepdim=True)
    return F.avg_pool2d(change, patch_size).flatten(1)


def pearson(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise Pearson correlation of (..., N) arrays; NaN for a row that is constant in either."""
    a, b = a - a.mean(-1, keepdims=True), b - b.mean(-1, keepdims=True)
    norm = np.sqrt((a**2).sum(-1) * (b**2).sum(-1))
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(norm > 0, (a * b).sum(-1) / norm, np.nan)


def spatial_diagnostic(residuals: np.ndarray, change: np.ndarray, episode: np.ndarray, counts: np.ndarray) -> dict:
    """Median correlation of each control's r_p with the RGB change and its interval. `residuals` (K, controls, N),
    `change` (K, N), `episode` each transition's test-episode position."""
    correlation = pearson(residuals, change[:, None])
    result = {"transitions": len(change), "episodes": int(len(np.unique(episode)))}
    for c, name in enumerate(CONTROLS):
        valid = np.isfinite(correlation[:, c])
        values, owners = correlation[valid, c], episode[valid]
        result[name] = {"constant_maps": int((~valid).sum()), "median": None, "ci": [None, None]}
        if valid.any():  # else every map or change was flat: a still scene has no correlation to report
            result[name] |= {"median": float(bootstrap.median(bootstrap.identity(counts.shape[1]), values, owners)[0]),
                             "ci": bootstrap.interval(bootstrap.median(counts, values, owners))}
    return result
