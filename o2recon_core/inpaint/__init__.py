"""In-painting stage: sketches, depth in-painting, mask projection, colour in-painting, masks."""

from o2recon_core.inpaint.backends import ClassicalInpainter, DiffusersInpainter, Inpainter, make_inpainter
from o2recon_core.inpaint.config import InpaintConfig
from o2recon_core.inpaint.sketch import load_sketches, simulate_sketches
from o2recon_core.inpaint.stage import run_inpaint_stage

__all__ = ["ClassicalInpainter", "DiffusersInpainter", "Inpainter", "InpaintConfig", "load_sketches",
           "make_inpainter", "run_inpaint_stage", "simulate_sketches"]
