"""Tests of the simulator, reference controller, episodes and closed loop (sim_collect/)."""
