"""NeuS volume rendering: `sampler` places samples along rays, `compositor` turns the field's SDF
and colour there into per-ray values, `renderer.NeuSRenderer` runs the two."""

from o2recon_core.render.renderer import NeuSRenderer, RenderResult

__all__ = ["NeuSRenderer", "RenderResult"]
