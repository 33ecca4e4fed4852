"""Train jepa_wam on a LeRobotDataset on disk, with LeRobot's own training loop (the one `lerobot-train` runs).

    python examples/train_local_dataset.py --dataset.repo_id=local/mt10 --dataset.root=data/mt10 \
        --policy.preset=metaworld --output_dir=outputs/jepa_wam_mt10

Without flags the policy is the paper's: frozen V-JEPA 2.1 ViT-L/16 (the official checkpoint, downloaded once),
Qwen/Qwen2.5-0.5B with LoRA 32/64, the DiT-L expert, H = 8, δ = 31, λ_wm = 0.5, AdamW 2e-4, bf16; batch 16 for 60k
steps. Any `--policy.<field>=<value>` sets a field of `JepaWamConfig`: `--policy.preset=metaworld` for LeRobot's
MetaWorld data, `--policy.transition_loss_weight=0` for the paper's "V-JEPA only" row, `--policy.repo_id=<you>/<name>`
to push the trained policy to the hub. `--cache_dir=DIR` first encodes every frame once with the frozen V-JEPA
(`jepawam-cache`) and trains on those features (0.60x the step time at full size).

A dataset to start from: `jepawam-demos --env.type=metaworld --env.task=mt10 --num_episodes=50 --root=data/mt10`.
"""

from dataclasses import dataclass, field
from pathlib import Path

from lerobot.configs.default import DatasetConfig
from lerobot.configs.train import TrainPipelineConfig
from lerobot.scripts.lerobot_train import train

from lerobot_policy_jepawam.cli.cache import CacheConfig, cache
from lerobot_policy_jepawam.cli.common import DatasetPath, parse
from lerobot_policy_jepawam.policies.jepa_wam.configuration_jepawam import JepaWamConfig


@dataclass
class TrainLocalConfig:
    dataset: DatasetPath
    policy: JepaWamConfig = field(default_factory=JepaWamConfig)
    output_dir: Path = Path("outputs/train/jepa_wam")
    steps: int = 60_000
    batch_size: int = 16  # per process: README's LIBERO run, on 8 GPUs
    save_freq: int = 10_000
    num_workers: int = 4
    cache_dir: Path | None = None  # encode the frozen features here first, then train on them


def main(args: list[str] | None = None) -> Path:
    """Train as `args` (default: the command line) say -> the last checkpoint's `pretrained_model` directory."""
    cfg = parse(TrainLocalConfig, args)
    # LeRobot refuses to start a run that pushes (its default) without a repo id; unnamed, the policy stays on disk.
    cfg.policy.push_to_hub = cfg.policy.repo_id is not None
    dataset = DatasetConfig(repo_id=cfg.dataset.repo_id, root=str(cfg.dataset.root) if cfg.dataset.root else None)
    if cfg.cache_dir:
        cache(CacheConfig(dataset=dataset, cache_dir=cfg.cache_dir, policy=cfg.policy))
        cfg.policy.feature_cache = str(cfg.cache_dir)
    train(TrainPipelineConfig(dataset=dataset, policy=cfg.policy, output_dir=cfg.output_dir, steps=cfg.steps,
                              batch_size=cfg.batch_size, save_freq=cfg.save_freq, num_workers=cfg.num_workers))
    checkpoint = cfg.output_dir / "checkpoints" / "last" / "pretrained_model"
    print(f"trained policy: {checkpoint}")
    return checkpoint


if __name__ == "__main__":
    main()
