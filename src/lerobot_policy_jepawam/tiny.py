"""Tiny stand-ins for the pretrained backbones, written in the official on-disk formats.

Machines without hub access (CI, the CPU quickstart) cannot fetch Qwen2.5 or the V-JEPA 2.1 `.pt`.
These writers produce a local Qwen directory (`config.json`, `model.safetensors`, Qwen2 BPE tokenizer)
and a V-JEPA checkpoint with the official key layout, so the real loading code runs unchanged on them.
"""

import json
from collections.abc import Iterable
from pathlib import Path

import torch
from tokenizers import Tokenizer, models, pre_tokenizers, trainers
from transformers import Qwen2Config, Qwen2Model, Qwen2Tokenizer

from .predictor import SYSTEM_PROMPT, build_prompt
from .vjepa import VJEPA_PRESETS, VJEPAEncoder

QWEN_SPECIALS = ["<|endoftext|>", "<|im_start|>", "<|im_end|>"]


def write_tiny_qwen(directory: str | Path, corpus: Iterable[str] = (), hidden_size: int = 64,
                    num_layers: int = 2, vocab_size: int = 512, init_std: float = 0.02, seed: int = 0) -> Path:
    """A random Qwen2 trunk and a byte-level BPE tokenizer trained on the prompt template (plus
    `corpus`), saved like a hub snapshot of Qwen/Qwen2.5-0.5B.

    To be *trained* from scratch, use a wide `init_std` (the quickstart uses 0.3): at Qwen's 0.02 the
    random attention is uniform over the few hundred tokens, the placeholder states come out the same for
    every image, and it takes far more steps than a CPU affords before the action expert sees the scene."""
    directory = Path(directory)
    texts = [build_prompt(t) for t in corpus] + [build_prompt("pick up the block"), SYSTEM_PROMPT]
    bpe = Tokenizer(models.BPE())
    bpe.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    bpe.train_from_iterator(texts, trainers.BpeTrainer(
        vocab_size=vocab_size - len(QWEN_SPECIALS), show_progress=False,
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
    ))
    bpe_model = json.loads(bpe.to_str())["model"]
    tokenizer = Qwen2Tokenizer(vocab=bpe_model["vocab"], merges=[tuple(m) for m in bpe_model["merges"]])
    tokenizer.add_special_tokens({"additional_special_tokens": QWEN_SPECIALS[1:]})
    tokenizer.save_pretrained(directory)

    torch.manual_seed(seed)
    config = Qwen2Config(
        vocab_size=len(tokenizer), hidden_size=hidden_size, intermediate_size=2 * hidden_size,
        num_hidden_layers=num_layers, num_attention_heads=4, num_key_value_heads=2,
        max_position_embeddings=4096, tie_word_embeddings=True, initializer_range=init_std,
    )
    Qwen2Model(config).save_pretrained(directory)
    return directory


def write_tiny_vjepa(path: str | Path, preset: str = "vit_tiny", key: str = "ema_encoder",
                     prefix: str = "module.backbone.", seed: int = 0) -> Path:
    """A random V-JEPA 2.1 encoder saved as the official training checkpoints are: the encoder under
    `key`, every name behind DDP/wrapper `prefix`es, beside other entries."""
    torch.manual_seed(seed)
    state = {prefix + k: v for k, v in VJEPAEncoder(VJEPA_PRESETS[preset]).state_dict().items()}
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({key: state, "epoch": 1, "predictor": {}}, path)
    return path
