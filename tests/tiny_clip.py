"""Builds a tiny random CLIP model folder, laid out like a real one, for offline tests.

The folder holds what `CLIPModel.from_pretrained` and `CLIPTokenizer.from_pretrained` read:
config.json, model.safetensors, a byte-level BPE vocabulary (every byte character and its
`</w>` form, the start and end tokens, no merges) and a preprocessor_config.json with CLIP's
mean and std. Random weights: embeddings mean nothing, but shapes, loading, tokenising and
gradients are the real code paths.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch
from transformers import CLIPConfig, CLIPModel, CLIPTokenizer

CLIP_MEAN = [0.48145466, 0.4578275, 0.40821073]
CLIP_STD = [0.26862954, 0.26130258, 0.27577711]


def byte_characters() -> list[str]:
    """The 256 characters byte-level BPE uses for bytes (GPT-2's printable remapping)."""
    printable = [*range(0x21, 0x7F), *range(0xA1, 0xAD), *range(0xAE, 0x100)]
    extra = (b for b in range(256) if b not in printable)
    mapped = {b: chr(b) for b in printable} | {b: chr(256 + i) for i, b in enumerate(extra)}
    return [mapped[b] for b in range(256)]


def write_vocab(folder: Path) -> tuple[Path, Path, dict[str, int]]:
    """vocab.json and merges.txt of a character-level CLIP BPE."""
    chars = byte_characters()
    tokens = chars + [c + "</w>" for c in chars] + ["<|startoftext|>", "<|endoftext|>"]
    vocab = {t: i for i, t in enumerate(tokens)}
    vocab_path, merges_path = folder / "vocab.json", folder / "merges.txt"
    vocab_path.write_text(json.dumps(vocab), encoding="utf-8")
    merges_path.write_text("#version: 0.2\n", encoding="utf-8")
    return vocab_path, merges_path, vocab


def build_tiny_clip(folder: Path, image_size: int = 32, patch_size: int = 8, seed: int = 0) -> Path:
    """Save a tiny random CLIP (width 32, 2 layers, 2 heads, projection 16) into `folder`."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    vocab_path, merges_path, vocab = write_vocab(folder)
    tokenizer = CLIPTokenizer(vocab=str(vocab_path), merges=str(merges_path), model_max_length=77)
    bos, eos = vocab["<|startoftext|>"], vocab["<|endoftext|>"]
    common = dict(hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=2)
    config = CLIPConfig(
        text_config=dict(common, vocab_size=len(vocab), max_position_embeddings=77,
                         bos_token_id=bos, eos_token_id=eos, pad_token_id=eos),
        vision_config=dict(common, image_size=image_size, patch_size=patch_size),
        projection_dim=16,
    )
    with torch.random.fork_rng():  # seeded weights without touching the caller's random state
        torch.manual_seed(seed)
        model = CLIPModel(config)
    model.save_pretrained(folder)
    tokenizer.save_pretrained(folder)
    preprocessor = {
        "image_processor_type": "CLIPImageProcessor", "do_resize": True, "size": {"shortest_edge": image_size},
        "do_center_crop": True, "crop_size": {"height": image_size, "width": image_size},
        "do_normalize": True, "image_mean": CLIP_MEAN, "image_std": CLIP_STD, "resample": 3,
    }
    (folder / "preprocessor_config.json").write_text(json.dumps(preprocessor, indent=2), encoding="utf-8")
    return folder
