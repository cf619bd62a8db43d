# Simulated wiping episodes from `make collect` (MCAP, DESIGN.md contract 1).
# Force/torque and twist are logged in the tool frame at 1 kHz; labels come from the
# /scenario/events JSON topic. See datasets/README.md for every key.
name: sim
description: MuJoCo wiping episodes (sim_collect), 1 kHz -> 100 Hz, tool frame
sources:
  - build/episodes/train/*.mcap
format: mcap
stamp: header
rate_hz: 100
window: {L: 20, stride: 1}
split: {seed: 0, train: 0.8, val: 0.1, test: 0.1}
quality:
  gap_tolerance_s: 0.05
  rate_tolerance: 0.25
  duplicates: drop
  out_of_order: error
  min_segment_s: 0.5
channels:
  force:
    topic: /ft_sensor/wrench
    fields: [wrench.force.x, wrench.force.y, wrench.force.z]
    frame: tool
  torque:
    topic: /ft_sensor/wrench
    fields: [wrench.torque.x, wrench.torque.y, wrench.torque.z]
    frame: tool
  lin_vel:
    topic: /tcp/twist
    fields: [twist.linear.x, twist.linear.y, twist.linear.z]
    frame: tool
  ang_vel:
    topic: /tcp/twist
    fields: [twist.angular.x, twist.angular.y, twist.angular.z]
    frame: tool
  position:
    topic: /tcp/pose
    fields: [pose.position.x, pose.position.y, pose.position.z]
  orientation:
    topic: /tcp/pose
    kind: quat_xyzw
    fields: [pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w]
velocity: {source: twist}
events: {topic: /scenario/events}
# Controller state (JSON, log time): kept in the canonical episodes for plots and calibration;
# the mode code is held (zero-order), not interpolated.
extras:
  target_force.z: {topic: /controller/state, field: target_force, stamp: log}
  # The tool's height above its reference path [m]: the contact-loss rule's gate (a table that
  # falls away leaves the tool at or below its path; coming off the step it is above it).
  height_over_path: {topic: /controller/state, field: height_over_path, stamp: log}
  stiffness_scale: {topic: /controller/state, field: stiffness_scale, stamp: log}
  mode: {topic: /controller/state, field: mode, stamp: log}
# The commanded target force is known to the controller ahead of the force: it conditions the
# model (velocity + command in; training's data.use_command: false ablates it).
command: [target_force.z]
