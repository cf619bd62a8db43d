"""sim_collect: the MuJoCo wiping cell, the reference controller, scenarios and MCAP episodes.

Modules: `surfaces` and `scene` (MJCF of the arm, sponge and surfaces), `ik` (start posture),
`reference` (wiping path on the surface and target force), `gains` (modes and gain laws),
`controller` (force-impedance controller at 1 kHz), `scenarios` (randomised specs and suites),
`runner` (`run_episode`), `collect` (parallel collection with a manifest), `plotting`,
`limit_detector` (a model-free baseline `Detector`), plus `vmp`, `wiping_pattern`,
`mcap_writer` and `detection`.
"""
