"""sim_collect: the MuJoCo wiping cell, the reference controller, scenarios and MCAP episodes."""
