"""`jepawam-pretrain-encoder`: V-JEPA's masked latent prediction at toy scale, written in the official layout."""

import sys

import pytest
import torch
from helpers import CAMERAS, write_dataset

from lerobot_policy_jepawam.cli.pretrain_encoder import main
from lerobot_policy_jepawam.cli.quickstart import PRETRAINED_ENCODER
from lerobot_policy_jepawam.models.pretraining import block_masks, visible_indices
from lerobot_policy_jepawam.models.vjepa import build_encoder, load_checkpoint_file, load_pretrained


def _args(root, output, steps: int) -> list[str]:
    return ["jepawam-pretrain-encoder", f"--dataset.root={root}", "--dataset.repo_id=local/jepawam_toy",
            f"--output={output}", "--vjepa_preset=vit_tiny", f"--camera_keys=[{','.join(CAMERAS)}]",
            "--future_offset=3", f"--steps={steps}", "--batch_size=8", "--warmup_steps=5", "--lr=2e-3",
            "--num_workers=0"]


def test_context_encoder_over_every_token_is_the_encoder():
    """Running the blocks over a kept subset gathers each token's own RoPE angles: keeping all tokens, in any
    order, reproduces the full forward pass token for token."""
    encoder = build_encoder("vit_tiny")
    pixels = torch.randn(2, 3, 2, 64, 64)
    order = torch.stack([torch.randperm(16), torch.randperm(16)])
    full = encoder(pixels)
    torch.testing.assert_close(encoder(pixels, keep=order), full.gather(1, order[..., None].expand(-1, -1, 64)))
    assert not torch.allclose(encoder(pixels, keep=order[:, :8]), full.gather(1, order[:, :8, None].expand(-1, -1, 64)),
                              atol=1e-4), "attention over fewer tokens must differ"


def test_block_masks_hide_rectangles_and_keep_a_common_count():
    g = torch.Generator().manual_seed(0)
    hidden = block_masks(16, 12, 12, blocks=4, scale=(0.1, 0.2), generator=g)
    share = hidden.float().mean(1)
    assert hidden.shape == (16, 144) and (share > 0.1).all() and (share < 0.85).all()
    keep = visible_indices(hidden, g)
    assert keep.shape[1] == int((~hidden).sum(1).min())
    assert not hidden.gather(1, keep).any(), "only visible tokens are kept"
    again = block_masks(16, 12, 12, blocks=4, scale=(0.1, 0.2), generator=torch.Generator().manual_seed(0))
    assert torch.equal(hidden, again)


@pytest.mark.slow
def test_pretraining_lowers_its_loss_writes_the_official_layout_and_resumes(tmp_path, monkeypatch):
    root = write_dataset(tmp_path / "data", episodes=2, length=12)
    output = tmp_path / "vjepa_toy.pt"
    monkeypatch.setattr(sys, "argv", _args(root, output, steps=20))
    main()
    first = load_checkpoint_file(str(output))
    assert {"encoder", "predictor", "target_encoder", "opt", "epoch"} <= set(first) and first["epoch"] == 20
    with pytest.raises(SystemExit, match="--resume"):
        main()  # never overwritten silently

    monkeypatch.setattr(sys, "argv", [*_args(root, output, steps=30), "--resume"])
    main()
    checkpoint = load_checkpoint_file(str(output))
    losses = checkpoint["losses"]
    assert checkpoint["epoch"] == 30 and len(losses) == 30 and losses[:20] == first["losses"]
    assert sum(losses[-5:]) < 0.92 * sum(losses[:5]), losses
    assert output.with_suffix(".png").stat().st_size > 0

    encoder = build_encoder("vit_tiny")
    load_pretrained(encoder, str(output))  # strict: every key of the preset, as --policy.vjepa_checkpoint loads it
    for name, tensor in encoder.state_dict().items():
        assert torch.equal(tensor, checkpoint["target_encoder"][name]), name


def test_the_shipped_stand_in_is_a_finished_run_that_loads_strictly_into_the_quickstart_preset():
    checkpoint = load_checkpoint_file(str(PRETRAINED_ENCODER))
    settings = checkpoint["pretrain_config"]
    assert settings["vjepa_preset"] == "vit_tiny_96" and checkpoint["epoch"] == settings["steps"]
    assert checkpoint["losses"][-1] < 0.6 * checkpoint["losses"][0]
    encoder = build_encoder("vit_tiny_96")
    load_pretrained(encoder, str(PRETRAINED_ENCODER))  # strict: every key and shape of the preset
