"""The extension's package when Blender installs this folder: hands on to o2recon_blender."""

from .o2recon_blender import register, unregister

__all__ = ["register", "unregister"]
