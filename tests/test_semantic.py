"""Semantic step: the tiny CLIP through the real loader, the loss on known values, reference
view selection and reference images."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from o2recon_core import camera
from o2recon_core.camera import Intrinsics
from o2recon_core.errors import ModelError
from o2recon_core.train.semantic import (ClipBackend, SemanticTargets, class_prompt, reference_images,
                                         select_reference_view, semantic_loss)
from o2recon_core.views import ObjectViews
from tiny_clip import build_tiny_clip

K = Intrinsics(80.0, 80.0, 39.5, 29.5, 80, 60)


@pytest.fixture(scope="module")
def clip_folder(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return build_tiny_clip(tmp_path_factory.mktemp("clip") / "tiny-clip")


@pytest.fixture(scope="module")
def clip(clip_folder: Path) -> ClipBackend:
    return ClipBackend.from_pretrained(clip_folder)


def make_views(colors: np.ndarray, masks: np.ndarray) -> ObjectViews:
    n = len(colors)
    pose = camera.look_at([0.0, -2.0, 0.0], [0.0, 0.0, 0.0])
    return ObjectViews(object_id=3, label="armchair", scene_path="", frame_ids=list(range(n)), intrinsics=K,
                       poses=np.stack([pose] * n), colors=colors, depths=np.ones(masks.shape, np.float32),
                       visible_masks=masks, updated_masks=masks.copy(), center=np.zeros(3), scale=1.0)


def test_clip_embeddings_are_unit_and_differentiable(clip: ClipBackend):
    images = torch.rand(2, 3, 224, 224, requires_grad=True)
    emb = clip.encode_images(images)
    assert emb.shape == (2, 16)
    torch.testing.assert_close(emb.norm(dim=-1), torch.ones(2))
    emb[:, 0].sum().backward()
    assert images.grad is not None and images.grad.abs().sum() > 0
    assert not any(p.requires_grad for p in clip.model.parameters())  # CLIP stays frozen
    text = clip.encode_text(["a chair", "an armchair", "a chair"])
    assert text.shape == (3, 16) and not text.requires_grad
    torch.testing.assert_close(text.norm(dim=-1), torch.ones(3))
    torch.testing.assert_close(text[0], text[2])
    assert not torch.allclose(text[0], text[1])


def test_clip_folder_problems_are_named(clip_folder: Path, tmp_path: Path):
    with pytest.raises(ModelError, match="not found"):
        ClipBackend.from_pretrained(tmp_path / "nowhere")
    broken = tmp_path / "broken"
    shutil.copytree(clip_folder, broken)
    (broken / "model.safetensors").unlink()
    for name in ("tokenizer.json", "vocab.json"):
        (broken / name).unlink()
    with pytest.raises(ModelError, match=r"model\.safetensors.*tokenizer\.json or vocab\.json"):
        ClipBackend.from_pretrained(broken)
    other = tmp_path / "other"
    shutil.copytree(clip_folder, other)
    cfg = json.loads((other / "config.json").read_text())
    (other / "config.json").write_text(json.dumps(cfg | {"model_type": "bert"}))
    with pytest.raises(ModelError, match="expected 'clip'"):
        ClipBackend.from_pretrained(other)


def test_semantic_loss_known_values():
    e = torch.eye(4)
    x, y = e[:1], e[1:2]
    assert semantic_loss(x, x, x, x, x).item() == pytest.approx(0.0, abs=1e-6)
    assert semantic_loss(x, x, y, y, y).item() == pytest.approx(4.0)
    # colour agrees with text and reference, normal agrees with neither: (2 - 1 - 0) + 0 + 1
    assert semantic_loss(x, y, x, x, x).item() == pytest.approx(2.0)
    # opposite embeddings cost twice as much as orthogonal ones; batches are averaged
    assert semantic_loss(-x, -x, x, x, x).item() == pytest.approx(8.0)
    batch = semantic_loss(torch.cat([x, y]), torch.cat([x, y]), x, x, x[0])
    assert batch.item() == pytest.approx(2.0)
    assert semantic_loss(3 * x, x, x, 2 * x, x).item() == pytest.approx(0.0, abs=1e-6)  # scale-free


@pytest.mark.parametrize("label, prompt", [("chair", "a chair"), ("armchair", "an armchair"),
                                           ("office_chair", "an office chair"),
                                           ("ottoman", "an ottoman"), ("unicorn toy", "a unicorn toy"),
                                           ("umbrella", "an umbrella"), ("hour glass", "an hour glass"),
                                           ("  ", "an object"), ("Easel", "an Easel")])
def test_class_prompt_articles(label: str, prompt: str):
    assert class_prompt(label) == prompt


class RednessClip:
    """A stand-in CLIP whose image embedding is the mean RGB and whose text means 'red'."""

    image_size = 32

    def encode_images(self, images: torch.Tensor) -> torch.Tensor:
        return torch.nn.functional.normalize(images.mean(dim=(2, 3)), dim=-1)

    def encode_text(self, prompts: list[str]) -> torch.Tensor:
        return torch.tensor([[1.0, 0.0, 0.0]]).expand(len(prompts), 3)


def test_reference_view_is_the_best_masked_crop():
    red, green = np.array([255, 0, 0], np.uint8), np.array([0, 255, 0], np.uint8)
    colors = np.zeros((3, K.height, K.width, 3), np.uint8)
    masks = np.zeros((3, K.height, K.width), bool)
    colors[0], colors[0, 20:40, 30:50] = green, red  # a red object on green
    masks[0, 20:40, 30:50] = True
    colors[1], colors[1, 20:40, 30:50] = red, green  # a green object on red: red only unmasked
    masks[1, 20:40, 30:50] = True
    colors[2] = red  # all red but no mask: never chosen
    assert select_reference_view(RednessClip(), make_views(colors, masks), "a red thing") == 0
    assert select_reference_view(RednessClip(), make_views(colors, masks)) == 0  # prompt from the label


def test_reference_images_and_targets_with_tiny_clip(clip: ClipBackend):
    rng = np.random.default_rng(0)
    colors = rng.integers(0, 255, (2, K.height, K.width, 3), dtype=np.uint8)
    masks = np.zeros((2, K.height, K.width), bool)
    masks[0, 10:50, 20:60] = True
    masks[1, 25:35, 35:45] = True
    views = make_views(colors, masks)
    facing = -views.poses[0][:3, 2]  # world normal pointing back at the camera
    normals = np.broadcast_to(facing, (2, K.height, K.width, 3)).astype(np.float32)
    valid = np.ones((2, K.height, K.width), bool)
    color, normal = reference_images(views, 0, normals, valid, size=48)
    assert color.shape == normal.shape == (1, 3, 48, 48)
    torch.testing.assert_close(color[0, :, 0, 0], torch.ones(3))  # white outside the mask
    torch.testing.assert_close(normal[0, :, 24, 24], torch.tensor([0.5, 0.5, 0.0]), atol=1e-5, rtol=0)
    src = torch.from_numpy(colors[0, 30, 40].astype(np.float32) / 255)
    assert (color[0, :, 24, 24] - src).abs().max() < 0.35  # the object's pixels, not background
    holes = normals.copy()
    holes[0, 10:20] = 0  # no normal known (e.g. in-painted): background, validity taken from the norm
    _, patchy = reference_images(views, 0, holes, size=48)  # crop rows map to image rows 6 + r
    torch.testing.assert_close(patchy[0, :, 8, 24], torch.ones(3))
    torch.testing.assert_close(patchy[0, :, 24, 24], normal[0, :, 24, 24])

    targets = SemanticTargets.build(clip, views, normals, valid)
    assert targets.prompt == "an armchair" and targets.reference_index in (0, 1)
    novel = torch.rand(2, 3, 64, 64, generator=torch.Generator().manual_seed(0)).requires_grad_(True)
    opt = torch.optim.Adam([novel], lr=0.05)
    losses = []
    for _ in range(6):
        opt.zero_grad()
        loss = targets.loss(clip, novel[:1], novel[1:])
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert 0.0 <= losses[0] <= 8.0 and losses[-1] < losses[0]
