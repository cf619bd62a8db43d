"""The torch-free detector runtime a controller links: bundle format, per-tick scoring, threshold.

Imports onnxruntime and numpy only (no torch, no simulator), so a robot's controller process can
load a bundle from `export.builder` and run it. `detection` holds the `Detector`/`Detection`
contract the runtime and any controller share, and `gain_law` the gains a controller moves
along on a detection (DESIGN.md eqs. 7/8).
"""
