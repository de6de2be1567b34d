"""Settings of the object's TSDF fusion (the `fusion` section of the settings tree): the volume
the trainer's observed-SDF targets and mesh extraction read, and how extraction blends it in."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class FusionConfig:
    voxel_m: float = 0.01  # the object's TSDF (observed SDF targets, extraction); truncation 4 voxels
    free_space_m: float = 0.15  # how far in front of the seen surface extraction knows space is empty
    # frames that must have seen a voxel for extraction to take the fused distance outright
    # (fewer share it with the field in proportion; fusion/blend.py). One look of the sensor is
    # closer than the field: at 3, the visible legs of a chair seen by 1-2 frames went to the
    # field and recall@2cm fell below TSDF's (docs/reconstruction.md)
    full_weight: float = 1.0
