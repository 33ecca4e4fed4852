"""`jepawam-import`: the authors' released JEPA-WAM policy as a jepa_wam `pretrained_model` directory.

    jepawam-import --checkpoint=JEPA_WAM/checkpoints/libero/<run>/checkpoints/step-040000-epoch-37-loss=0.0262.pt \\
        --unnorm_key=libero_spatial_no_noops --output_dir=jepa_wam_libero_spatial

The checkpoint's run directory (two levels up) holds the run's config.json and dataset_statistics.json. The directory
written then works as any checkpoint: `lerobot-eval --policy.path=DIR`, `lerobot-train --policy.path=DIR`.
"""

import logging
from dataclasses import dataclass
from pathlib import Path

from lerobot.utils.utils import init_logging

from lerobot_policy_jepawam.cli.common import fail, parse
from lerobot_policy_jepawam.flags import switch
from lerobot_policy_jepawam.release.importer import import_release

logger = logging.getLogger(__name__)


@dataclass
class ImportConfig:
    """The authors' release run to import, and where to write the jepa_wam directory."""

    checkpoint: Path  # <run>/checkpoints/<step>.pt of the authors' release
    output_dir: Path  # the pretrained_model directory to write
    unnorm_key: str | None = None  # suite of dataset_statistics.json, e.g. libero_spatial_no_noops; unset: its only one
    base_vlm: Path | None = None  # the base VLM's run dir or .pt: checks the release's frozen projector against it
    qwen_model: str = "Qwen/Qwen2.5-0.5B"  # Qwen dir or hub id (its config and tokenizer)
    preset: str = "libero_release"  # the preset the release must fit ('none': no check)
    float32: bool = switch()  # write every weight in fp32 (by default each keeps its released dtype: V-JEPA bf16)
    allow_pickle: bool = switch()  # fully unpickle the checkpoint, which runs its code: trusted files only
    push_to_hub: bool = switch()  # upload the directory to --repo_id
    repo_id: str | None = None  # the hub repo for --push_to_hub

    def __post_init__(self):
        if self.push_to_hub and not self.repo_id:
            raise ValueError("--push_to_hub needs --repo_id")


def main(args: list[str] | None = None) -> None:
    cfg = parse(ImportConfig, args)
    init_logging()
    try:
        out = import_release(cfg.checkpoint, cfg.output_dir, cfg.unnorm_key, cfg.base_vlm, cfg.qwen_model,
                             None if cfg.preset == "none" else cfg.preset, cfg.allow_pickle, float32=cfg.float32)
    except (ValueError, KeyError, FileNotFoundError, RuntimeError) as err:
        fail(err.args[0] if isinstance(err, KeyError) else str(err))
    if cfg.push_to_hub:
        from huggingface_hub import HfApi

        api = HfApi()
        api.create_repo(cfg.repo_id, exist_ok=True)
        api.upload_folder(repo_id=cfg.repo_id, folder_path=out)
        logger.info("Pushed to https://huggingface.co/%s", cfg.repo_id)


if __name__ == "__main__":
    main()
