"""`jepawam-pretrain-encoder`: V-JEPA's own self-supervised objective, at toy scale, for a stand-in encoder.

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

The output is the official training-checkpoint layout (`encoder`, `predictor`, `target_encoder`, `opt`, `epoch`
...), so `--policy.vjepa_checkpoint=FILE` loads it (the EMA `target_encoder`, as for V-JEPA's own files), the
feature cache fingerprints its weights, and `--resume` continues a run from it.
"""

import copy
import logging
import math
from dataclasses import dataclass, field, fields
from functools import partial
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from lerobot_policy_jepawam.cli.common import parse, saved_figure, switch
from lerobot_policy_jepawam.data.files import write_atomically
from lerobot_policy_jepawam.models.vjepa import (
    VJEPA_PRESETS,
    RoPE3D,
    VJEPABlock,
    build_encoder,
    load_checkpoint_file,
    preprocess,
)

logger = logging.getLogger(__name__)


@dataclass
class PretrainConfig:
    vjepa_preset: str = "vit_tiny_96"  # the encoder's size: a key of models/vjepa.py's VJEPA_PRESETS
    # The views, each clip a sample of its own.
    camera_keys: list[str] = field(default_factory=lambda: ["observation.images.front", "observation.images.side"])
    future_offset: int = 8  # δ of the 2-frame clips, in frames (the `tiny` policy preset's)
    steps: int = 1500  # optimizer steps
    batch_size: int = 32  # frames per step, each view a clip, through both paths
    lr: float = 5e-4  # AdamW's peak, reached after the warmup; a cosine decay to 0 follows
    weight_decay: float = 0.04  # AdamW's
    warmup_steps: int = 100  # of linear warmup
    ema: tuple[float, float] = (0.99, 1.0)  # target-encoder momentum, rising linearly over the run
    mask_blocks: int = 4  # hidden rectangles per clip
    mask_block_scale: tuple[float, float] = (0.1, 0.2)  # each block's share of the grid
    predictor_dim: int = 48  # the narrow predictor's width
    predictor_depth: int = 2  # its blocks
    predictor_heads: int = 4  # its attention heads
    seed: int = 0  # of the weights, the masks and the frames' order

    def __post_init__(self):
        if self.vjepa_preset not in VJEPA_PRESETS:
            raise ValueError(f"unknown `--vjepa_preset` {self.vjepa_preset!r}; choose one of {sorted(VJEPA_PRESETS)}")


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
    def __init__(self, cfg: PretrainConfig):
        super().__init__()
        self.cfg = cfg
        self.encoder = build_encoder(cfg.vjepa_preset)
        self.target_encoder = copy.deepcopy(self.encoder).requires_grad_(False)
        spec = self.encoder.spec
        self.predictor = MaskedPredictor(spec.embed_dim, cfg.predictor_dim, cfg.predictor_depth, cfg.predictor_heads,
                                         spec.pretrained_grid)

    def loss(self, clips: Tensor, generator: torch.Generator) -> Tensor:
        """clips (B, 3, T, S, S), ImageNet-normalised -> the dense L1 between prediction and EMA target."""
        with torch.no_grad():
            target = self.target_encoder(clips)
            target = F.layer_norm(target, target.shape[-1:])
        _, grid = self.encoder.embed(clips[:1])
        hidden = block_masks(clips.shape[0], grid[1], grid[2], self.cfg.mask_blocks, self.cfg.mask_block_scale,
                             generator)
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


def learning_rate(cfg: PretrainConfig, step: int) -> float:
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    progress = (step - cfg.warmup_steps) / max(1, cfg.steps - cfg.warmup_steps)
    return cfg.lr * 0.5 * (1 + math.cos(math.pi * min(1.0, progress)))


def save(path: Path, model: Pretrainer, optimizer: torch.optim.Optimizer, step: int, losses: list[float]) -> None:
    """The official layout; an interrupted save keeps the last file."""
    checkpoint = {
        "encoder": model.encoder.state_dict(),
        "predictor": model.predictor.state_dict(),
        "target_encoder": model.target_encoder.state_dict(),
        "opt": optimizer.state_dict(),
        "epoch": step,
        "loss": losses[-1] if losses else float("nan"),
        "losses": losses,
        "batch_size": model.cfg.batch_size,
        "pretrain_config": {f.name: _plain(getattr(model.cfg, f.name)) for f in fields(PretrainConfig)},
    }
    write_atomically(path, partial(torch.save, checkpoint))


def _plain(value):
    """A setting as `weights_only` loading reads it back: tuples are not among its types."""
    return list(value) if isinstance(value, tuple) else value


def resume(path: Path, model: Pretrainer, optimizer: torch.optim.Optimizer) -> tuple[int, list[float]]:
    checkpoint = load_checkpoint_file(str(path))
    saved = checkpoint.get("pretrain_config", {})
    if saved.get("vjepa_preset") != model.cfg.vjepa_preset:
        raise ValueError(f"{path} was pretrained with vjepa_preset={saved.get('vjepa_preset')!r}, not "
                         f"{model.cfg.vjepa_preset!r}; resume with the same `--vjepa_preset` or another `--output`")
    model.encoder.load_state_dict(checkpoint["encoder"])
    model.predictor.load_state_dict(checkpoint["predictor"])
    model.target_encoder.load_state_dict(checkpoint["target_encoder"])
    optimizer.load_state_dict(checkpoint["opt"])
    return int(checkpoint["epoch"]), list(checkpoint["losses"])


def pretrain(cfg: PretrainConfig, batches, output: Path, resume_run: bool = False, save_every: int = 250,
             progress: bool = True) -> list[float]:
    """Train on `batches` (an iterator of (B, V, 2, 3, H, W) frames, endless) and write `output`; returns the
    per-step losses of the whole run (resumed ones included)."""
    from tqdm import tqdm

    torch.manual_seed(cfg.seed)
    model = Pretrainer(cfg)
    trained = [p for p in model.parameters() if p.requires_grad]
    optimizer = torch.optim.AdamW(trained, lr=cfg.lr, weight_decay=cfg.weight_decay)
    start, losses = resume(output, model, optimizer) if resume_run else (0, [])
    generator = torch.Generator().manual_seed(cfg.seed + start)
    size = model.encoder.spec.img_size
    bar = tqdm(range(start, cfg.steps), initial=start, total=cfg.steps, desc="pretrain encoder", unit="step",
               disable=not progress)
    for step in bar:
        images, videos = clip_pair(next(batches), size)
        loss = model.loss(images, generator) + model.loss(videos, generator)
        for group in optimizer.param_groups:
            group["lr"] = learning_rate(cfg, step)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        model.update_target(cfg.ema[0] + (cfg.ema[1] - cfg.ema[0]) * step / max(1, cfg.steps - 1))
        losses.append(loss.item())
        bar.set_postfix(loss=f"{losses[-1]:.4f}")
        if (step + 1) % save_every == 0 or step + 1 == cfg.steps:
            save(output, model, optimizer, step + 1, losses)
    return losses


def dataset_clips(repo_id: str, root: Path, cfg: PretrainConfig, num_workers: int = 1):
    """Endless shuffled batches (B, V, 2, 3, H, W) of frames t and t+δ in [0, 1] from a LeRobotDataset (LeRobot
    clamps t+δ to the episode's last frame, as for the policy's target)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata

    from lerobot_policy_jepawam.sim.demos import video_backend

    meta = LeRobotDatasetMetadata(repo_id, root=root)
    missing = [key for key in cfg.camera_keys if key not in meta.camera_keys]
    if missing:
        raise KeyError(f"cameras {missing} are not in the dataset (it has {meta.camera_keys}); set `--camera_keys`")
    delta = {key: [0, cfg.future_offset / meta.fps] for key in cfg.camera_keys}
    dataset = LeRobotDataset(repo_id, root=root, delta_timestamps=delta, video_backend=video_backend())
    loader = torch.utils.data.DataLoader(dataset, batch_size=cfg.batch_size, shuffle=True, drop_last=True,
                                         num_workers=num_workers, generator=torch.Generator().manual_seed(cfg.seed))
    if len(loader) == 0:
        raise ValueError(f"the dataset has {len(dataset)} frames, fewer than `--batch_size` {cfg.batch_size}")
    while True:
        for batch in loader:
            yield torch.stack([batch[key] for key in cfg.camera_keys], 1)


def plot_losses(losses: list[float], path: Path) -> None:
    window = max(1, len(losses) // 50)
    smooth = torch.tensor(losses).unfold(0, window, 1).mean(1) if len(losses) >= window else torch.tensor(losses)
    with saved_figure(path, figsize=(6, 3.5)) as (_, ax):
        ax.plot(range(window, window + len(smooth)), smooth.tolist())
        ax.set_xlabel("step")
        ax.set_ylabel(f"L1 to the EMA target (mean of {window})")
        ax.set_title("stand-in V-JEPA pretraining (image + 2-frame clips)")


@dataclass
class FramesDataset:
    """The LeRobotDataset whose camera frames train the encoder."""

    root: Path  # its directory, as jepawam-demos writes one
    repo_id: str = "local/jepawam_fetch"  # the name it was written under


@dataclass(kw_only=True)
class PretrainEncoderConfig(PretrainConfig):
    """Pretrain a stand-in V-JEPA on a LeRobotDataset's camera frames with V-JEPA's masked latent prediction; the
    written file is `--policy.vjepa_checkpoint` for the policy."""

    dataset: FramesDataset
    output: Path  # the .pt to write, and to resume from
    resume: bool = switch()  # continue the run saved in --output
    num_workers: int = 1  # the DataLoader's

    def __post_init__(self):
        super().__post_init__()
        if self.resume and not self.output.is_file():
            raise ValueError(f"--resume: {self.output} does not exist")
        if not self.resume and self.output.exists():
            raise ValueError(f"{self.output} exists; pass --resume to continue it or choose another --output")


def pretrain_encoder(cfg: PretrainEncoderConfig) -> None:
    cfg.output.parent.mkdir(parents=True, exist_ok=True)
    batches = dataset_clips(cfg.dataset.repo_id, cfg.dataset.root, cfg, cfg.num_workers)
    losses = pretrain(cfg, batches, cfg.output, cfg.resume)
    plot_losses(losses, cfg.output.with_suffix(".png"))
    print(f"encoder written to {cfg.output} (loss {losses[0]:.4f} -> {losses[-1]:.4f}); use it with "
          f"--policy.vjepa_preset={cfg.vjepa_preset} --policy.vjepa_checkpoint={cfg.output}")


def main() -> None:
    pretrain_encoder(parse(PretrainEncoderConfig))


if __name__ == "__main__":
    main()
