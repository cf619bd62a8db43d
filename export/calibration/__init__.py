"""Threshold calibration and evaluation of a bundle on episodes, beside the model-free baselines.

Runs the torch-free runtime (`export.runtime`) over labelled episodes: `calibrate` picks the
integral threshold with a conformal bound on false alarms, `evaluate` reports detection,
latency and false alarms on unseen episodes.
"""
