"""Seconds per denoising step of a real-size Stable Diffusion 1.5 in-painting UNet on this CPU.

    python benchmarks/bench_unet_step.py [--threads 2] [--size 512] [--steps 3] [--frames 26]

The UNet is built from SD 1.5 in-painting's configuration (9 input channels, blocks 320-640-
1280-1280, cross-attention width 768, ~860 M parameters) with random weights: the cost of a
step does not depend on the weights, and nothing is downloaded. One step is what
`DiffusersInpainter` runs per denoising step: a latent of size/8 squared, batch 2 when the
guidance scale is above 1 (classifier-free guidance runs the prompt and the empty prompt
together), 77 text tokens. The first step is warm-up and not counted.

It then prints what the in-painting stage costs with the default settings on an object with
`--frames` views and `--sketches` sketched frames: depth calls = sketches x fills (2 with
depth_fill=select) x depth_samples, colour calls = every frame, each `diffusion_steps` steps.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402

from o2recon_core.inpaint.config import InpaintConfig  # noqa: E402
from o2recon_core.inpaint.cost import duration_text  # noqa: E402

SD15_INPAINT_UNET = dict(
    sample_size=64, in_channels=9, out_channels=4, layers_per_block=2, block_out_channels=(320, 640, 1280, 1280),
    down_block_types=("CrossAttnDownBlock2D", "CrossAttnDownBlock2D", "CrossAttnDownBlock2D", "DownBlock2D"),
    up_block_types=("UpBlock2D", "CrossAttnUpBlock2D", "CrossAttnUpBlock2D", "CrossAttnUpBlock2D"),
    cross_attention_dim=768, attention_head_dim=8, norm_num_groups=32, act_fn="silu", flip_sin_to_cos=True,
    freq_shift=0, downsample_padding=1, mid_block_scale_factor=1, norm_eps=1e-5, center_input_sample=False)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--size", type=int, default=InpaintConfig.diffusion_size, help="crop size in pixels")
    p.add_argument("--steps", type=int, default=3, help="timed steps (after one warm-up step)")
    p.add_argument("--batch", type=int, default=2, help="2: classifier-free guidance (the default 7.5); 1: none")
    p.add_argument("--frames", type=int, default=26, help="the object's views (colour calls)")
    p.add_argument("--sketches", type=int, default=2, help="sketched frames")
    p.add_argument("--fills", type=int, default=2, help="depth fills per sketched frame (2: depth_fill=select)")
    args = p.parse_args()

    from diffusers import UNet2DConditionModel

    torch.set_num_threads(args.threads)
    load_start = os.getloadavg()
    t = time.perf_counter()
    torch.manual_seed(0)
    unet = UNet2DConditionModel(**SD15_INPAINT_UNET).eval()
    build_s = time.perf_counter() - t
    params = sum(q.numel() for q in unet.parameters())
    latent = args.size // 8
    sample = torch.randn(args.batch, 9, latent, latent)
    text = torch.randn(args.batch, 77, 768)
    times = []
    with torch.inference_mode():
        for i in range(args.steps + 1):
            t = time.perf_counter()
            unet(sample, torch.tensor(999 - 20 * i), encoder_hidden_states=text)
            times.append(time.perf_counter() - t)
    step_s = sum(times[1:]) / args.steps
    cfg = InpaintConfig()
    depth_calls = args.sketches * args.fills * cfg.depth_samples
    steps = (depth_calls + args.frames) * cfg.diffusion_steps
    print(f"torch {torch.__version__}, {args.threads} thread(s), {os.cpu_count()} cores; load average "
          f"{load_start[0]:.2f} before, {os.getloadavg()[0]:.2f} after")
    print(f"SD 1.5 in-painting UNet, random weights: {params / 1e6:.0f} M parameters, built in {build_s:.1f} s")
    print(f"latent {latent}x{latent} (crop {args.size}), batch {args.batch}: warm-up step {times[0]:.2f} s, "
          f"{step_s:.2f} s per step (mean of {args.steps}: {', '.join(f'{x:.2f}' for x in times[1:])})")
    print(f"default stage on {args.frames} frames, {args.sketches} sketched: {depth_calls} depth + {args.frames} "
          f"colour calls x {cfg.diffusion_steps} steps = {steps} UNet steps: ~{duration_text(steps * step_s)} "
          "(UNet only; each call adds a VAE encode and decode)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
