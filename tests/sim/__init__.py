"""Tests of sim_collect/: the simulator, reference controller, episodes and closed-loop runs."""
