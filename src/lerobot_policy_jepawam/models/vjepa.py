"""V-JEPA 2.1 encoder (Mur-Labadia et al., 2026), written to load the official `.pt` checkpoints.

transformers only ships V-JEPA 2.0, whose RoPE pairs frequencies differently, has a single tubelet
patch embedding and one final norm, so it cannot run 2.1 weights. This module reproduces the parts of
`facebookresearch/vjepa2:app/vjepa_2_1` that inference needs, with the same state-dict names:

- two tokenizers: `patch_embed_img` (one frame, + `img_mod_embed`) and `patch_embed` (2-frame tubelet,
  + `video_mod_embed`); both give a 24x24 grid at 384 px, so an image and a 2-frame clip align patch for patch;
- 3D RoPE on interleaved frequency pairs, with height/width positions rescaled to the 16x16 pretraining grid;
- output = the last of the four hierarchical LayerNorms (`norms_block[-1]`) applied to the last block.

`VJEPA_NUMERICS` chooses how it rounds: in fp32 throughout but for autocast's matmuls, or as the authors' release.
"""

import http.client
import logging
import pickle
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import urlparse

import torch
import torch.nn.functional as F
from torch import Tensor, nn

logger = logging.getLogger(__name__)

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
# Names what `preprocess` does; the feature cache records it, so a change here invalidates old caches.
PREPROCESSING = f"bicubic antialiased resize, clamp [0, 1], ImageNet mean {IMAGENET_MEAN} std {IMAGENET_STD}"
CHECKPOINT_ENCODER_KEYS = ("target_encoder", "ema_encoder", "encoder")
OFFICIAL_CHECKPOINTS = {
    "vit_large": "https://dl.fbaipublicfiles.com/vjepa2/vjepa2_1_vitl_dist_vitG_384.pt",
    "vit_giant": "https://dl.fbaipublicfiles.com/vjepa2/vjepa2_1_vitg_384.pt",
}
# How the encoder rounds (`vjepa_numerics`), by the dtype of its weights and residual stream. "fp32": RoPE and norms
# in fp32 too, whatever precision autocast gives the matmuls. "release_bf16": as the authors' release was trained and
# evaluated, the whole ViT cast to bf16 (`vjepa_vit.py`) under CUDA autocast(bf16). Norms then run in fp32 (autocast
# runs layer_norm in fp32). RoPE (`modules.py`) builds its frequency exponents in the activations' dtype, bf16, takes
# their powers in fp32 (autocast runs `pow` and `reciprocal` in fp32) and the angles and the rotation in bf16 (autocast
# runs the einsum of positions and frequencies in bf16). Written out here, that holds with or without autocast, on
# any device (`tests/artifacts/make_vjepa_release_bf16.py`).
VJEPA_NUMERICS = {"fp32": torch.float32, "release_bf16": torch.bfloat16}


@dataclass(frozen=True)
class VJEPASpec:
    embed_dim: int
    depth: int
    num_heads: int
    mlp_hidden_dim: int
    img_size: int = 384
    patch_size: int = 16
    tubelet_size: int = 2
    # RoPE positions are rescaled to the grid the model was pretrained on (256 px / 16).
    pretrained_grid: int = 16

    @property
    def grid(self) -> int:
        return self.img_size // self.patch_size

    @property
    def num_patches(self) -> int:
        return self.grid * self.grid


VJEPA_PRESETS = {
    "vit_large": VJEPASpec(embed_dim=1024, depth=24, num_heads=16, mlp_hidden_dim=4096),
    "vit_giant": VJEPASpec(embed_dim=1408, depth=40, num_heads=22, mlp_hidden_dim=6144),
    # Same code path at sizes that run in milliseconds on a CPU (head_dim 16: 4+4+4 rotated dims):
    # tests use the first, the CPU quickstart the second (12x12 patches of 8 px at 96 px).
    "vit_tiny": VJEPASpec(embed_dim=64, depth=2, num_heads=4, mlp_hidden_dim=128, img_size=64),
    "vit_tiny_96": VJEPASpec(embed_dim=64, depth=2, num_heads=4, mlp_hidden_dim=128, img_size=96, patch_size=8),
}


def _rope_angles(positions: Tensor, dim: int, dtype: torch.dtype) -> tuple[Tensor, Tensor]:
    """cos/sin for one axis in `dtype`, each frequency repeated for its (2j, 2j+1) pair: shape (N, dim)."""
    exponent = torch.arange(dim // 2, dtype=dtype, device=positions.device) / (dim / 2)
    omega = 1.0 / 10000 ** exponent.float()
    freq = positions[:, None].to(dtype) * omega[None].to(dtype)
    return freq.cos().repeat_interleave(2, dim=-1), freq.sin().repeat_interleave(2, dim=-1)


def _rotate_pairs(x: Tensor) -> Tensor:
    x1, x2 = x.unflatten(-1, (-1, 2)).unbind(-1)
    return torch.stack((-x2, x1), dim=-1).flatten(-2)


class RoPE3D(nn.Module):
    """Per-head rotary embedding over (frame, row, col); the last head_dim % 6 dims stay unrotated."""

    def __init__(self, head_dim: int, pretrained_grid: int, dtype: torch.dtype = torch.float32):
        super().__init__()
        self.axis_dim = 2 * ((head_dim // 3) // 2)
        self.pretrained_grid = pretrained_grid
        self.dtype = dtype

    def angles(self, frames: int, rows: int, cols: int, device: torch.device) -> tuple[Tensor, Tensor]:
        t, h, w = torch.meshgrid(
            torch.arange(frames, device=device),
            torch.arange(rows, device=device),
            torch.arange(cols, device=device),
            indexing="ij",
        )
        h = h.flatten() * (self.pretrained_grid - 1) / max(rows - 1, 1)  # in the authors' order: same rounding
        w = w.flatten() * (self.pretrained_grid - 1) / max(cols - 1, 1)
        per_axis = [_rope_angles(p, self.axis_dim, self.dtype) for p in (t.flatten(), h, w)]
        return torch.cat([c for c, _ in per_axis], -1), torch.cat([s for _, s in per_axis], -1)

    @staticmethod
    def rotate(x: Tensor, cos: Tensor, sin: Tensor) -> Tensor:
        n = cos.shape[-1]
        # In the angles' precision: fp32 ones lift bf16 queries and keys to fp32, bf16 ones (release) keep them bf16.
        rotated = x[..., :n] * cos + _rotate_pairs(x[..., :n]) * sin
        return torch.cat([rotated.to(x.dtype), x[..., n:]], dim=-1)


class Attention(nn.Module):
    def __init__(self, dim: int, num_heads: int):
        super().__init__()
        self.num_heads = num_heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: Tensor, cos: Tensor, sin: Tensor) -> Tensor:
        b, n, d = x.shape
        q, k, v = self.qkv(x).unflatten(-1, (3, self.num_heads, -1)).permute(2, 0, 3, 1, 4)
        q, k = RoPE3D.rotate(q, cos, sin), RoPE3D.rotate(k, cos, sin)
        x = F.scaled_dot_product_attention(q, k, v)
        return self.proj(x.transpose(1, 2).reshape(b, n, d))


class MLP(nn.Module):
    """Token-wise Linear -> GELU -> Linear, after a LayerNorm with `norm`: V-JEPA's and both world-model heads'."""

    def __init__(self, in_dim: int, hidden_dim: int, out_dim: int | None = None, approximate: str = "none",
                 norm: bool = False):
        super().__init__()
        self.norm = nn.LayerNorm(in_dim) if norm else nn.Identity()
        self.fc1 = nn.Linear(in_dim, hidden_dim)
        self.act = nn.GELU(approximate=approximate)
        self.fc2 = nn.Linear(hidden_dim, out_dim or in_dim)

    def forward(self, x: Tensor) -> Tensor:
        return self.fc2(self.act(self.fc1(self.norm(x))))


class LayerNorm(nn.LayerNorm):
    """In fp32 whatever dtype its weights are held in, as autocast runs layer_norm."""

    def forward(self, x: Tensor) -> Tensor:
        return F.layer_norm(x.float(), self.normalized_shape, self.weight.float(), self.bias.float(), self.eps)


class VJEPABlock(nn.Module):
    def __init__(self, dim: int, num_heads: int, mlp_hidden_dim: int):
        super().__init__()
        self.norm1 = LayerNorm(dim, eps=1e-6)
        self.attn = Attention(dim, num_heads)
        self.norm2 = LayerNorm(dim, eps=1e-6)
        self.mlp = MLP(dim, mlp_hidden_dim)

    def forward(self, x: Tensor, cos: Tensor, sin: Tensor) -> Tensor:
        # A norm's fp32 output goes on in the stream's dtype: rounded to bf16 once (release), as autocast does.
        x = x + self.attn(self.norm1(x).to(x.dtype), cos, sin)
        return x + self.mlp(self.norm2(x).to(x.dtype))


class PatchEmbed3D(nn.Module):
    def __init__(self, dim: int, patch_size: int, tubelet_size: int):
        super().__init__()
        self.proj = nn.Conv3d(3, dim, kernel_size=(tubelet_size, patch_size, patch_size),
                              stride=(tubelet_size, patch_size, patch_size))

    def forward(self, x: Tensor) -> Tensor:
        return self.proj(x).flatten(2).transpose(1, 2)


class VJEPAEncoder(nn.Module):
    """Frozen-by-convention V-JEPA 2.1 ViT. Input pixels are ImageNet-normalised, 5-D (B, 3, T, H, W):
    T == 1 takes the image path, T == 2 the video (tubelet) path. Output (B, N, D) in fp32, raster order."""

    def __init__(self, spec: VJEPASpec, numerics: str = "fp32"):
        super().__init__()
        self.spec = spec
        self.dtype = VJEPA_NUMERICS[numerics]
        d = spec.embed_dim
        self.patch_embed = PatchEmbed3D(d, spec.patch_size, spec.tubelet_size)
        self.patch_embed_img = PatchEmbed3D(d, spec.patch_size, 1)
        self.img_mod_embed = nn.Parameter(torch.zeros(1, 1, d))
        self.video_mod_embed = nn.Parameter(torch.zeros(1, 1, d))
        self.blocks = nn.ModuleList(VJEPABlock(d, spec.num_heads, spec.mlp_hidden_dim) for _ in range(spec.depth))
        # The official model keeps one norm per hierarchical output; inference uses only the last one.
        self.norms_block = nn.ModuleList(LayerNorm(d, eps=1e-6) for _ in range(4))
        self.rope = RoPE3D(d // spec.num_heads, spec.pretrained_grid, self.dtype)
        self.apply(_init_weights)
        self.to(self.dtype)

    @property
    def embed_dim(self) -> int:
        return self.spec.embed_dim

    def forward(self, pixels: Tensor, keep: Tensor | None = None) -> Tensor:
        """`keep` (B, K) token indices runs the blocks over those tokens alone, at their own positions: the
        context encoder of V-JEPA's masked pretraining (`encoder_pretraining.py`)."""
        x, grid = self.embed(pixels.to(self.dtype))
        cos, sin = self.rope.angles(*grid, pixels.device)
        if keep is not None:
            x = x.gather(1, keep[..., None].expand(-1, -1, x.shape[-1]))
            cos, sin = cos[keep][:, None], sin[keep][:, None]  # (B, 1, K, dims): per sample, broadcast over heads
        for block in self.blocks:
            x = block(x, cos, sin)
        return self.norms_block[-1](x)

    def embed(self, pixels: Tensor) -> tuple[Tensor, tuple[int, int, int]]:
        """Pixels -> patch tokens (B, N, D) with their modality embedding, and the (frames, rows, cols) grid."""
        if pixels.ndim != 5 or pixels.shape[1] != 3:
            raise ValueError(f"V-JEPA expects (B, 3, T, H, W) pixels, got {tuple(pixels.shape)}")
        _, _, frames, height, width = pixels.shape
        if frames == 1:
            x = self.patch_embed_img(pixels) + self.img_mod_embed
            temporal = 1
        elif frames % self.spec.tubelet_size == 0:
            x = self.patch_embed(pixels) + self.video_mod_embed
            temporal = frames // self.spec.tubelet_size
        else:
            raise ValueError(f"V-JEPA takes 1 frame or a multiple of {self.spec.tubelet_size}, got {frames}")
        p = self.spec.patch_size
        return x, (temporal, height // p, width // p)


def _init_weights(module: nn.Module) -> None:
    if isinstance(module, nn.Linear):
        nn.init.trunc_normal_(module.weight, std=0.02)
        nn.init.zeros_(module.bias)
    elif isinstance(module, nn.LayerNorm):
        nn.init.ones_(module.weight)
        nn.init.zeros_(module.bias)


def resize(images: Tensor, size: tuple[int, int]) -> Tensor:
    """(..., 3, H, W) floats in [0, 1] -> (..., 3, *size), bicubic and antialiased as the paper (and the authors'
    `Resize((384, 384), BICUBIC)`, no crop). Bicubic overshoot is clamped back to [0, 1], as PIL does when it
    resizes uint8 images."""
    if tuple(images.shape[-2:]) == tuple(size):
        return images
    x = F.interpolate(images.reshape(-1, *images.shape[-3:]), size=tuple(size), mode="bicubic",
                      align_corners=False, antialias=True)
    return x.clamp(0.0, 1.0).reshape(*images.shape[:-2], *size)


def preprocess(images: Tensor, size: int) -> Tensor:
    """(..., 3, H, W) floats in [0, 1] -> `resize` to size x size and ImageNet normalisation."""
    x = resize(images.float(), (size, size))
    mean = x.new_tensor(IMAGENET_MEAN)[:, None, None]
    std = x.new_tensor(IMAGENET_STD)[:, None, None]
    return (x - mean) / std


def clean_checkpoint(checkpoint: dict) -> tuple[dict[str, Tensor], str]:
    """Pick the encoder from an official checkpoint and strip DDP/wrapper prefixes."""
    for key in CHECKPOINT_ENCODER_KEYS:
        if key in checkpoint:
            state = {k.replace("module.", "").replace("backbone.", ""): v for k, v in checkpoint[key].items()}
            return state, key
    raise KeyError(
        f"no encoder in the V-JEPA checkpoint: expected one of {CHECKPOINT_ENCODER_KEYS}, "
        f"found top-level keys {sorted(checkpoint)}"
    )


def download(url: str, setting: str) -> Path:
    """The file at `url` in torch's hub cache (`$TORCH_HOME/hub/checkpoints`), downloaded there on first use."""
    cached = Path(torch.hub.get_dir()) / "checkpoints" / Path(urlparse(url).path).name
    if not cached.is_file():
        logger.info("Downloading %s to %s", url, cached)
        cached.parent.mkdir(parents=True, exist_ok=True)
        try:
            torch.hub.download_url_to_file(url, str(cached))  # through a temporary file: never leaves a partial one
        except (OSError, http.client.HTTPException) as err:  # no network, an HTTP error, a dropped connection
            raise RuntimeError(f"could not download {cached.name} from {url} to {cached} ({err}). Copy the file "
                               f"there, or pass a local copy with `--policy.{setting}=PATH`.") from None
    return cached


def load_checkpoint_file(path: str, allow_pickle: bool = False, what: str = "V-JEPA checkpoint",
                         opt_in: str = "set `vjepa_allow_pickle=true`", setting: str = "vjepa_checkpoint") -> dict:
    """Load a `.pt` file or URL (`setting` names the option that holds it). Official checkpoints hold only tensors
    and plain containers, so `weights_only=True` reads them; full unpickling runs arbitrary code and needs an
    explicit opt-in."""
    url = path if path.startswith(("http://", "https://")) else None
    file = download(url, setting) if url else Path(path)
    if not file.is_file():
        raise FileNotFoundError(f"{what} not found: {path}")
    try:
        return torch.load(file, map_location="cpu", weights_only=not allow_pickle, mmap=True)
    except pickle.UnpicklingError as err:
        raise RuntimeError(f"the {what} {path!r} holds more than tensors and needs full unpickling, which can run "
                           f"arbitrary code: {opt_in} only if you trust the file.") from err
    except (RuntimeError, EOFError) as err:
        fix = (f"Delete it to download {url} again, or pass a local copy with `--policy.{setting}=PATH`." if url
               else "Download it again.")
        raise RuntimeError(f"could not read the {what} {str(file)!r} (truncated or corrupted?): {err}. {fix}") from err


def load_pretrained(encoder: VJEPAEncoder, path: str, allow_pickle: bool = False,
                    setting: str = "vjepa_checkpoint") -> None:
    state, key = clean_checkpoint(load_checkpoint_file(path, allow_pickle, setting=setting))
    expected = encoder.state_dict()
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    mismatched = sorted(k for k in set(state) & set(expected) if state[k].shape != expected[k].shape)
    if missing or unexpected or mismatched:
        raise ValueError(
            f"V-JEPA checkpoint {path!r} ['{key}'] does not fit the configured encoder "
            f"(embed_dim={encoder.spec.embed_dim}, depth={encoder.spec.depth}): "
            f"missing {missing[:8]}{'...' if len(missing) > 8 else ''}, "
            f"unexpected {unexpected[:8]}{'...' if len(unexpected) > 8 else ''}, "
            f"shape mismatch {[(k, tuple(state[k].shape), tuple(expected[k].shape)) for k in mismatched[:4]]}. "
            "Set `vjepa_preset` to the checkpoint's architecture."
        )
    encoder.load_state_dict(state, strict=True)
    logger.info("Loaded V-JEPA 2.1 weights from %s ['%s']", path, key)


def build_encoder(preset: str, numerics: str = "fp32") -> VJEPAEncoder:
    if preset not in VJEPA_PRESETS:
        raise ValueError(f"unknown `vjepa_preset` {preset!r}; choose one of {sorted(VJEPA_PRESETS)}")
    return VJEPAEncoder(VJEPA_PRESETS[preset], numerics)
