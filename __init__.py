"""The extension's package when Blender installs this folder: hands on to o2recon_blender.

Blender imports this folder as a package (`bl_ext.<repo>.o2recon`). pytest also imports it, as
the package of the checkout's folder, and a folder name that is no Python name (a clone in
`o2recon-main/`) gives it no parent package for the relative import: then there is nothing to
hand on, and the tests must still run.
"""

if __package__:
    from .o2recon_blender import register, unregister

    __all__ = ["register", "unregister"]
