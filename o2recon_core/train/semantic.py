"""The semantic consistency step: a frozen CLIP, the reference view, and the paper's loss.

CLIP (ViT-B/32 in the paper) is loaded from a local folder only. Images reach it as tensors,
resized and normalised in torch, so the loss differentiates back into the rendered novel views.
Reference images use the conventions of `novel_views.py`: white background, camera-space
normals coloured as (n + 1) / 2, square crop around the object x1.2.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from o2recon_core.errors import ModelError, O2ReconError
from o2recon_core.train.novel_views import BACKGROUND, normal_image, square_box, square_crop
from o2recon_core.views import ObjectViews

#: OpenAI CLIP's pixel statistics, used when the folder has no preprocessor_config.json.
CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)
WEIGHT_FILES = ("model.safetensors", "model.safetensors.index.json",
                "pytorch_model.bin", "pytorch_model.bin.index.json")


def check_clip_folder(path: Path) -> None:
    """Raise ModelError naming everything a CLIP folder lacks (config, weights, tokenizer)."""
    if not path.is_dir():
        raise ModelError(f"{path}: CLIP model folder not found")
    missing = []
    if not (path / "config.json").is_file():
        missing.append("config.json")
    if not any((path / f).is_file() for f in WEIGHT_FILES):
        missing.append(" or ".join(WEIGHT_FILES[::2]))
    if not (path / "tokenizer.json").is_file() and not all((path / f).is_file() for f in ("vocab.json", "merges.txt")):
        missing.append("tokenizer.json or vocab.json + merges.txt")
    if missing:
        raise ModelError(f"{path}: incomplete CLIP model folder, missing {'; '.join(missing)}")
    try:
        model_type = json.loads((path / "config.json").read_text()).get("model_type")
    except (OSError, ValueError) as exc:
        raise ModelError(f"{path / 'config.json'}: unreadable ({exc})") from exc
    if model_type != "clip":
        raise ModelError(f"{path / 'config.json'}: model_type is {model_type!r}, expected 'clip'")


def _pixel_stats(path: Path) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """Mean and std from preprocessor_config.json, CLIP's standard values otherwise."""
    cfg_path = path / "preprocessor_config.json"
    if not cfg_path.is_file():
        return CLIP_MEAN, CLIP_STD
    try:
        cfg = json.loads(cfg_path.read_text())
        mean, std = cfg.get("image_mean", CLIP_MEAN), cfg.get("image_std", CLIP_STD)
        return tuple(float(x) for x in mean), tuple(float(x) for x in std)
    except (OSError, ValueError, TypeError) as exc:
        raise ModelError(f"{cfg_path}: unreadable ({exc})") from exc


def _embedding(out: object) -> torch.Tensor:
    """The projected embedding from a tensor or a model output (transformers 5.x: pooler_output)."""
    if isinstance(out, torch.Tensor):
        return out
    for key in ("pooler_output", "image_embeds", "text_embeds"):
        value = getattr(out, key, None)
        if isinstance(value, torch.Tensor):
            return value
    raise TypeError(f"unexpected CLIP output {type(out).__name__}")


class ClipBackend:
    """A frozen CLIP: differentiable image embeddings, text embeddings, both L2-normalised."""

    def __init__(self, model: torch.nn.Module, tokenizer: object, mean: tuple[float, ...], std: tuple[float, ...],
                 image_size: int, device: torch.device) -> None:
        self.model = model.eval().requires_grad_(False).to(device)
        self.tokenizer = tokenizer
        self.device = device
        self.image_size = int(image_size)
        self.mean = torch.tensor(mean, dtype=torch.float32, device=device).view(1, 3, 1, 1)
        self.std = torch.tensor(std, dtype=torch.float32, device=device).view(1, 3, 1, 1)

    @classmethod
    def from_pretrained(cls, path: str | Path, device: str | torch.device = "cpu") -> "ClipBackend":
        """Load model and tokenizer from a local folder (never downloads)."""
        from transformers import CLIPModel, CLIPTokenizer  # heavy: only when a CLIP is used

        path = Path(path)
        check_clip_folder(path)
        mean, std = _pixel_stats(path)
        try:
            model = CLIPModel.from_pretrained(path, local_files_only=True)
            tokenizer = CLIPTokenizer.from_pretrained(path, local_files_only=True)
        except (OSError, ValueError, KeyError, RuntimeError) as exc:
            raise ModelError(f"{path}: could not load the CLIP model ({exc})") from exc
        return cls(model, tokenizer, mean, std, model.config.vision_config.image_size, torch.device(device))

    def encode_images(self, images: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) RGB in [0, 1] -> (B, D) unit embeddings; gradients reach `images`."""
        x = images.to(self.device, torch.float32)
        if x.shape[-2:] != (self.image_size, self.image_size):
            x = F.interpolate(x, size=(self.image_size, self.image_size), mode="bilinear",
                              align_corners=False, antialias=True)
        features = _embedding(self.model.get_image_features(pixel_values=(x - self.mean) / self.std))
        return F.normalize(features, dim=-1)

    @torch.no_grad()
    def encode_text(self, prompts: list[str]) -> torch.Tensor:
        """(len(prompts), D) unit text embeddings."""
        tokens = self.tokenizer(list(prompts), padding=True, truncation=True, return_tensors="pt")
        features = self.model.get_text_features(input_ids=tokens["input_ids"].to(self.device),
                                                attention_mask=tokens["attention_mask"].to(self.device))
        return F.normalize(_embedding(features), dim=-1)


_AN_EXCEPTIONS = ("uni", "use", "usa", "usb", "uten", "uri", "one", "eu", "ewe")  # vowel letters sounding /j/, /w/
_AN_SILENT_H = ("hour", "honest", "honor", "honour", "heir")


def class_prompt(label: str) -> str:
    """'a {label}' with the right article: 'a chair', 'an armchair', 'a unicorn', 'an hour glass'."""
    label = " ".join(label.replace("_", " ").split()) or "object"
    low = label.lower()
    vowel = low[0] in "aeiou" and not low.startswith(_AN_EXCEPTIONS)
    return f"{'an' if vowel or low.startswith(_AN_SILENT_H) else 'a'} {label}"


def semantic_loss(novel_color_emb: torch.Tensor, novel_normal_emb: torch.Tensor, ref_color_emb: torch.Tensor,
                  ref_normal_emb: torch.Tensor, text_emb: torch.Tensor) -> torch.Tensor:
    """(2 - cos(Cn, T) - cos(Nn, T)) + (1 - cos(Cn, Cr)) + (1 - cos(Nn, Nr)), averaged over the
    batch; embeddings (B, D) or (D,), broadcast against each other. 0 when all agree, 4 when the
    novel embeddings are orthogonal to the targets."""
    def cos(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        return (F.normalize(a, dim=-1) * F.normalize(b, dim=-1)).sum(-1)

    per_view = ((2 - cos(novel_color_emb, text_emb) - cos(novel_normal_emb, text_emb))
                + (1 - cos(novel_color_emb, ref_color_emb)) + (1 - cos(novel_normal_emb, ref_normal_emb)))
    return per_view.mean()


def _object_crop(color: np.ndarray, mask: np.ndarray, box: tuple[float, float, float, float], size: int) -> torch.Tensor:
    """(1, 3, size, size) crop of an 8-bit colour frame, white outside the mask."""
    rgb = torch.from_numpy(np.ascontiguousarray(color)).float().div(255.0)
    m = torch.from_numpy(np.ascontiguousarray(mask)).float().unsqueeze(-1)
    composite = (rgb * m + (1 - m) * BACKGROUND).permute(2, 0, 1).unsqueeze(0)
    return square_crop(composite, box, size)


@torch.no_grad()
def select_reference_view(clip: ClipBackend, views: ObjectViews, prompt: str | None = None,
                          batch_size: int = 8) -> int:
    """Index of the frame whose object crop (updated mask, square x1.2, white background) best
    matches `prompt` (default: `class_prompt(views.label)`) by image-text cosine. Frames with an
    empty mask are never chosen."""
    text = clip.encode_text([prompt or class_prompt(views.label)])[0]
    scores = np.full(len(views), -np.inf)
    crops, indices = [], []
    for i, (color, mask) in enumerate(zip(views.colors, views.updated_masks)):
        box = square_box(torch.from_numpy(np.ascontiguousarray(mask)))
        if box is not None:
            crops.append(_object_crop(color, mask, box, clip.image_size))
            indices.append(i)
    if not crops:
        raise O2ReconError(f"object {views.object_id} ({views.label}): no frame has a non-empty mask")
    for start in range(0, len(crops), batch_size):
        emb = clip.encode_images(torch.cat(crops[start:start + batch_size]))
        scores[indices[start:start + batch_size]] = (emb @ text).cpu().numpy()
    return int(np.argmax(scores))


def reference_images(views: ObjectViews, index: int, normals_world: np.ndarray,
                     normals_valid: np.ndarray | None = None, size: int = 224) -> tuple[torch.Tensor, torch.Tensor]:
    """Colour and normal images (1, 3, size, size) of training frame `index`, cropped like the
    novel views: the updated mask's square x1.2, white outside the mask. Normals (a prior's
    (N, H, W, 3) world normals and validity; without validity, the non-zero normals count) are
    turned into that camera's space; masked pixels without a valid normal (e.g. in-painted,
    with a depth prior) are background."""
    mask = views.updated_masks[index]
    box = square_box(torch.from_numpy(np.ascontiguousarray(mask)))
    if box is None:
        raise O2ReconError(f"object {views.object_id} ({views.label}): frame {index} has an empty mask")
    color = _object_crop(views.colors[index], mask, box, size)
    valid = np.linalg.norm(normals_world[index], axis=-1) > 0.5 if normals_valid is None else normals_valid[index]
    weight = torch.from_numpy((mask & valid).astype(np.float32))
    n_cam = torch.from_numpy((normals_world[index] @ views.poses[index][:3, :3]).astype(np.float32))
    normal = normal_image(n_cam * weight.unsqueeze(-1), weight).permute(2, 0, 1).unsqueeze(0)
    return color, square_crop(normal, box, size)


@dataclass
class SemanticTargets:
    """What the semantic step compares novel views with: text and reference-view embeddings."""

    prompt: str
    reference_index: int
    text_emb: torch.Tensor  # (1, D)
    ref_color_emb: torch.Tensor  # (1, D)
    ref_normal_emb: torch.Tensor  # (1, D)

    @classmethod
    @torch.no_grad()
    def build(cls, clip: ClipBackend, views: ObjectViews, normals_world: np.ndarray, normals_valid: np.ndarray,
              prompt: str | None = None) -> "SemanticTargets":
        """Prompt from the label (unless given), best reference view, and its embeddings."""
        prompt = prompt or class_prompt(views.label)
        index = select_reference_view(clip, views, prompt)
        color, normal = reference_images(views, index, normals_world, normals_valid, clip.image_size)
        emb = clip.encode_images(torch.cat([color, normal]))
        return cls(prompt, index, clip.encode_text([prompt]), emb[:1], emb[1:])

    def loss(self, clip: ClipBackend, novel_color: torch.Tensor, novel_normal: torch.Tensor) -> torch.Tensor:
        """The semantic loss of rendered (B, 3, S, S) colour and normal images (differentiable)."""
        emb = clip.encode_images(torch.cat([novel_color, novel_normal]))
        b = len(novel_color)
        return semantic_loss(emb[:b], emb[b:], self.ref_color_emb, self.ref_normal_emb, self.text_emb)
