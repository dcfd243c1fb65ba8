"""Pretraining the frozen encoders of the small presets offline, on the simulator's own renders.

Rooms: ``kinds`` (what a pixel shows: geom -> kind of object or place), ``frames`` (the frame set:
scenes, cameras, poses, segmentation and depth), ``vision`` (the DINOv3-shaped ViT's dense objective),
``probe`` (ridge probes from frozen patch tokens to object positions), ``weights`` (writing the weights
in the real checkpoints' formats, the manifest, the cache folder). Imported by nothing below it.
"""
