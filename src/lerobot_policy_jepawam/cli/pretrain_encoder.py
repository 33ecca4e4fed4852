"""`jepawam-pretrain-encoder`: V-JEPA's own self-supervised objective, at toy scale, for a stand-in encoder.

It trains the stand-in with V-JEPA's masked latent prediction (models/pretraining.py) on a LeRobotDataset's camera
frames, each view a sample.

The output is the official training-checkpoint layout (`encoder`, `predictor`, `target_encoder`, `opt`, `epoch`
...), so `--policy.vjepa_checkpoint=FILE` loads it (the EMA `target_encoder`, as for V-JEPA's own files), the
feature cache fingerprints its weights, and `--resume` continues a run from it.
"""

import logging
import math
from dataclasses import dataclass, field, fields
from functools import partial
from pathlib import Path

import torch

from lerobot_policy_jepawam.cli.common import parse, saved_figure
from lerobot_policy_jepawam.data.files import write_atomically
from lerobot_policy_jepawam.flags import switch
from lerobot_policy_jepawam.models.pretraining import Pretrainer, clip_pair
from lerobot_policy_jepawam.models.vjepa import VJEPA_PRESETS, load_checkpoint_file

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


def learning_rate(cfg: PretrainConfig, step: int) -> float:
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    progress = (step - cfg.warmup_steps) / max(1, cfg.steps - cfg.warmup_steps)
    return cfg.lr * 0.5 * (1 + math.cos(math.pi * min(1.0, progress)))


def save(path: Path, cfg: PretrainConfig, model: Pretrainer, optimizer: torch.optim.Optimizer, step: int,
         losses: list[float]) -> None:
    """The official layout; an interrupted save keeps the last file."""
    checkpoint = {
        "encoder": model.encoder.state_dict(),
        "predictor": model.predictor.state_dict(),
        "target_encoder": model.target_encoder.state_dict(),
        "opt": optimizer.state_dict(),
        "epoch": step,
        "loss": losses[-1] if losses else float("nan"),
        "losses": losses,
        "batch_size": cfg.batch_size,
        "pretrain_config": {f.name: _plain(getattr(cfg, f.name)) for f in fields(PretrainConfig)},
    }
    write_atomically(path, partial(torch.save, checkpoint))


def _plain(value):
    """A setting as `weights_only` loading reads it back: tuples are not among its types."""
    return list(value) if isinstance(value, tuple) else value


def resume(path: Path, cfg: PretrainConfig, model: Pretrainer,
           optimizer: torch.optim.Optimizer) -> tuple[int, list[float]]:
    checkpoint = load_checkpoint_file(str(path))
    saved = checkpoint.get("pretrain_config", {})
    if saved.get("vjepa_preset") != cfg.vjepa_preset:
        raise ValueError(f"{path} was pretrained with vjepa_preset={saved.get('vjepa_preset')!r}, not "
                         f"{cfg.vjepa_preset!r}; resume with the same `--vjepa_preset` or another `--output`")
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
    model = Pretrainer(cfg.vjepa_preset, cfg.predictor_dim, cfg.predictor_depth, cfg.predictor_heads, cfg.mask_blocks,
                       cfg.mask_block_scale)
    trained = [p for p in model.parameters() if p.requires_grad]
    optimizer = torch.optim.AdamW(trained, lr=cfg.lr, weight_decay=cfg.weight_decay)
    start, losses = resume(output, cfg, model, optimizer) if resume_run else (0, [])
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
            save(output, cfg, model, optimizer, step + 1, losses)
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
