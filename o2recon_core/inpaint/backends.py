"""In-painting backends behind one small interface: a classical fill and Stable Diffusion.

The stage hands every backend *object-masked* images (the object's pixels, black elsewhere),
as the paper does (I_n = I_n o M_n), and a bool mask of the pixels to fill. Grey images are depth
maps written as 8-bit grey. A backend returns an image of the same shape; only pixels inside the
mask may differ from the input.
"""

from __future__ import annotations

import json
from abc import ABC, abstractmethod
from pathlib import Path

import cv2
import numpy as np

from o2recon_core.errors import ModelError
from o2recon_core.inpaint.config import InpaintConfig
from o2recon_core.inpaint.cost import StepMeter


class Inpainter(ABC):
    """Fills `mask` in `image` (uint8, (H, W, 3) colour or (H, W) grey), guided by `prompt`."""

    name: str = "inpainter"

    def inpaint(self, image: np.ndarray, mask: np.ndarray, prompt: str, seed: int) -> np.ndarray:
        image = np.asarray(image)
        mask = np.asarray(mask, dtype=bool)
        if image.dtype != np.uint8 or image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] != 3):
            raise ValueError(f"in-painting needs a uint8 grey or RGB image, not {image.dtype} {image.shape}")
        if mask.shape != image.shape[:2]:
            raise ValueError(f"mask of shape {mask.shape} does not match image {image.shape[:2]}")
        if not mask.any():
            return image.copy()
        out = self._fill(image, mask, prompt, seed)
        result = image.copy()
        result[mask] = out[mask]  # paste only inside the mask
        return result

    @abstractmethod
    def _fill(self, image: np.ndarray, mask: np.ndarray, prompt: str, seed: int) -> np.ndarray:
        """An image of the same shape whose pixels inside `mask` are the fill."""


class ClassicalInpainter(Inpainter):
    """OpenCV Telea fill that propagates the object's own pixels into the mask.

    Black pixels (0 in every channel) outside the mask count as 'no data', not as colour: the
    stage's inputs are object-masked images and depth maps with 0 = invalid, so only the object
    itself acts as a source and the fill never fades into the black surround. The fill ignores
    `prompt` and `seed` (it is deterministic); pixels no source reaches stay 0.
    """

    name = "classical"

    def __init__(self, radius: int = 5, pad: int = 24) -> None:
        self.radius = radius
        self.pad = pad  # the fill runs on the mask's bounding box grown by this (speed)

    def _fill(self, image: np.ndarray, mask: np.ndarray, prompt: str, seed: int) -> np.ndarray:
        out = np.zeros_like(image)
        vv, uu = np.nonzero(mask)
        H, W = mask.shape
        y0, y1 = max(vv.min() - self.pad, 0), min(vv.max() + 1 + self.pad, H)
        x0, x1 = max(uu.min() - self.pad, 0), min(uu.max() + 1 + self.pad, W)
        for ys, xs in ((slice(y0, y1), slice(x0, x1)), (slice(0, H), slice(0, W))):
            sub, sub_mask = image[ys, xs], mask[ys, xs]
            known = ~sub_mask & (sub.reshape(*sub_mask.shape, -1).max(axis=2) > 0)
            if known.any():
                out[ys, xs] = cv2.inpaint(sub, (~known).astype(np.uint8), self.radius, cv2.INPAINT_TELEA)
                break  # else: no source near the mask, try the whole image
        return out


_REQUIRED_COMPONENTS = ("unet", "vae", "text_encoder", "tokenizer", "scheduler")


def validate_model_folder(path: str | Path) -> Path:
    """Check a Stable Diffusion in-painting folder before loading it; ModelError names what is missing."""
    path = Path(path)
    if not path.is_dir():
        raise ModelError(f"{path}: model folder does not exist")
    index = path / "model_index.json"
    if not index.is_file():
        raise ModelError(f"{path}: not a diffusers pipeline folder (model_index.json is missing)")
    try:
        components = json.loads(index.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ModelError(f"{index}: unreadable ({exc})") from exc
    missing = [c for c in _REQUIRED_COMPONENTS if not (path / c).is_dir()]
    listed = [c for c in _REQUIRED_COMPONENTS if c not in components]
    if missing or listed:
        raise ModelError(f"{path}: incomplete pipeline; missing component folders: "
                         f"{', '.join(sorted(set(missing + listed)))}")
    unet_config = path / "unet" / "config.json"
    if not unet_config.is_file():
        raise ModelError(f"{unet_config}: missing")
    try:
        in_channels = json.loads(unet_config.read_text()).get("in_channels")
    except (OSError, json.JSONDecodeError) as exc:
        raise ModelError(f"{unet_config}: unreadable ({exc})") from exc
    if in_channels != 9:
        raise ModelError(f"{path}: not an in-painting model (its UNet takes {in_channels} channels, "
                         "an in-painting UNet takes 9); use e.g. stable-diffusion-2-inpainting")
    return path


def square_crop_box(mask: np.ndarray, enlarge: float) -> tuple[int, int, int]:
    """(x0, y0, side) of a square around the mask's bounding box, enlarged, at least the image's
    short side (as the release: SD sees as much context as a 512 crop of the upscaled image),
    shifted to stay inside the image where it fits."""
    H, W = mask.shape
    vv, uu = np.nonzero(mask)
    y0, y1, x0, x1 = vv.min(), vv.max() + 1, uu.min(), uu.max() + 1
    side = int(max(np.ceil(max(y1 - y0, x1 - x0) * enlarge), min(H, W)))
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    bx = int(round(cx - side / 2))
    by = int(round(cy - side / 2))
    if side <= W:
        bx = min(max(bx, 0), W - side)
    if side <= H:
        by = min(max(by, 0), H - side)
    return bx, by, side


def _crop_padded(image: np.ndarray, x0: int, y0: int, side: int) -> np.ndarray:
    """image[y0:y0+side, x0:x0+side] with zeros where the square leaves the image."""
    H, W = image.shape[:2]
    out = np.zeros((side, side) + image.shape[2:], image.dtype)
    sx0, sy0, sx1, sy1 = max(x0, 0), max(y0, 0), min(x0 + side, W), min(y0 + side, H)
    out[sy0 - y0:sy1 - y0, sx0 - x0:sx1 - x0] = image[sy0:sy1, sx0:sx1]
    return out


class DiffusersInpainter(Inpainter):
    """Stable Diffusion in-painting (diffusers) on a square crop around the mask.

    The crop is resized to `size` x `size` (512 for SD), in-painted with a seeded generator,
    resized back and pasted only inside the mask. fp16 on CUDA, float32 elsewhere. With a
    `meter` (the stage sets one), every denoising step is counted and reported.
    """

    name = "diffusers"

    def __init__(self, model_path: str | Path, device: str | None = None, size: int = 512,
                 steps: int = 50, guidance_scale: float = 7.5, enlarge: float = 1.2) -> None:
        path = validate_model_folder(model_path)
        try:
            import torch
            from diffusers import StableDiffusionInpaintPipeline
        except ImportError as exc:
            raise ModelError(f"the diffusers backend needs the 'diffusion' extra ({exc})") from exc
        self.device = device or ("cuda" if torch.cuda.is_available() else "cpu")
        dtype = torch.float16 if self.device.startswith("cuda") else torch.float32
        try:
            pipe = StableDiffusionInpaintPipeline.from_pretrained(
                path, local_files_only=True, safety_checker=None, requires_safety_checker=False)
        except (OSError, ValueError, KeyError) as exc:
            raise ModelError(f"{path}: cannot load the in-painting pipeline ({exc})") from exc
        pipe.set_progress_bar_config(disable=True)
        self.pipe = pipe.to(self.device, dtype)  # (not from_pretrained's dtype: its name changed in 0.3x)
        self.size, self.steps, self.guidance_scale, self.enlarge = size, steps, guidance_scale, enlarge
        self.meter: StepMeter | None = None
        self._torch = torch

    def _on_step(self, pipe: object, index: int, timestep: object, tensors: dict) -> dict:
        """diffusers' `callback_on_step_end`: one denoising step is done."""
        if self.meter is not None:
            self.meter.step(int(index))
        return tensors

    def _fill(self, image: np.ndarray, mask: np.ndarray, prompt: str, seed: int) -> np.ndarray:
        from PIL import Image

        grey = image.ndim == 2
        rgb = np.repeat(image[..., None], 3, axis=2) if grey else image
        x0, y0, side = square_crop_box(mask, self.enlarge)
        crop = _crop_padded(rgb, x0, y0, side)
        crop_mask = _crop_padded(mask.astype(np.uint8) * 255, x0, y0, side)
        interp = cv2.INTER_CUBIC if side < self.size else cv2.INTER_AREA
        crop_in = cv2.resize(crop, (self.size, self.size), interpolation=interp)
        mask_in = cv2.resize(crop_mask, (self.size, self.size), interpolation=cv2.INTER_NEAREST)
        generator = self._torch.Generator(device="cpu").manual_seed(int(seed))
        with self._torch.inference_mode():
            result = self.pipe(prompt=prompt, image=Image.fromarray(crop_in), mask_image=Image.fromarray(mask_in),
                               height=self.size, width=self.size, num_inference_steps=self.steps,
                               guidance_scale=self.guidance_scale, generator=generator,
                               callback_on_step_end=self._on_step).images[0]
        out_crop = np.asarray(result.convert("RGB"), dtype=np.uint8)
        back = cv2.INTER_AREA if side < self.size else cv2.INTER_CUBIC
        out_crop = cv2.resize(out_crop, (side, side), interpolation=back)
        out = rgb.copy()
        H, W = mask.shape
        sx0, sy0, sx1, sy1 = max(x0, 0), max(y0, 0), min(x0 + side, W), min(y0 + side, H)
        out[sy0:sy1, sx0:sx1] = out_crop[sy0 - y0:sy1 - y0, sx0 - x0:sx1 - x0]
        if grey:
            return np.round(out.astype(np.float32).mean(axis=2)).astype(np.uint8)
        return out


def make_inpainter(config: InpaintConfig) -> Inpainter:
    """The backend the configuration names, validated and loaded."""
    config.validate()
    if config.backend == "classical":
        return ClassicalInpainter()
    return DiffusersInpainter(config.model_path, config.device, size=config.diffusion_size,
                              steps=config.diffusion_steps, guidance_scale=config.guidance_scale,
                              enlarge=config.crop_enlarge)
