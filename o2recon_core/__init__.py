"""o2recon core: O2-Recon's pipeline as a torch package (never imports bpy).

Data flows one way: scan -> object -> in-painted views -> field -> mesh.
"""

__version__ = "0.1.0"
