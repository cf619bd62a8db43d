# Closed-loop episodes where the controller with bundle 1 got stuck (`make adapt`): recorded by
# `forcewatch demo build/bundles/sim --record build/episodes/closed_loop` into its stuck/ folder.
# The ground-truth event windows stay labelled abnormal (from /scenario/events) and the training
# data module leaves them out (normal_only); the soft (ADAPTIVE) and RECOVERY parts after the
# event are the new normal data that member 2 learns. Same channels and rate as sim.yaml.
name: sim_stuck
description: closed-loop MuJoCo wiping episodes stuck out of NORMAL with bundle 1, 1 kHz -> 100 Hz
sources:
  - build/episodes/closed_loop/stuck/*.mcap
format: mcap
stamp: header
rate_hz: 100
window: {L: 20, stride: 1}
split: {seed: 0, train: 0.75, val: 0.25, test: 0.0}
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
  stiffness_scale: {topic: /controller/state, field: stiffness_scale, stamp: log}
  mode: {topic: /controller/state, field: mode, stamp: log}
# Same conditioning input as sim.yaml: a member added to its mixture must read the same channels.
command: [target_force.z]
