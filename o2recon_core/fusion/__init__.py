"""Depth fusion: the object's TSDF volume, shared by the baseline, the trainer and extraction."""
