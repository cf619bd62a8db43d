"""Closed-loop runs of a bundle in the simulator: demo, recordings, stuck and recovery verdicts.

The simulator's controller is driven by the runtime's detections (`export.runtime`); this is the
only place the simulator and a bundle meet, so the runtime never imports the simulator.
"""
