# Real KUKA LBR iiwa 7 R800 recording (../shared/realdata/csv, see SOURCES.md there): Cartesian
# pose of the flange in iiwa_link_0 (our world frame) and the Cartesian wrench at the flange
# (our tool frame), exported from ROS topics with header stamps split into secs/nsecs columns,
# ~8-10 ms apart with duplicates. There is no twist: the velocity is differentiated from the
# pose (Savitzky-Golay over 90 ms at any grid rate) and rotated into the tool frame. One 30 s recording is cut into 5 s
# chunks so the split by episode has episodes to deal out. The task-phase `.tag` column is not
# an anomaly label, so the dataset has no events (all windows normal).
name: kuka_iiwa
description: KUKA iiwa tag_multimodal CSV (real robot), pose-derived velocity, 100 Hz
sources:
  - ../shared/realdata/csv/kuka_iiwa_tag_multimodal.csv
format: csv
rate_hz: 100
window: {L: 20, stride: 1}
split: {seed: 0, train: 0.6, val: 0.2, test: 0.2, chunk_s: 5.0}
quality:
  gap_tolerance_s: 0.1
  rate_tolerance: 0.25
  duplicates: drop
  out_of_order: error
  min_segment_s: 1.0
anti_alias: {min_ratio: 1.1}
channels:
  force:
    fields: [.CartesianWrench.wrench.force.x, .CartesianWrench.wrench.force.y,
             .CartesianWrench.wrench.force.z]
    frame: tool
    stamp: {secs: .CartesianWrench.header.stamp.secs, nsecs: .CartesianWrench.header.stamp.nsecs}
  torque:
    fields: [.CartesianWrench.wrench.torque.x, .CartesianWrench.wrench.torque.y,
             .CartesianWrench.wrench.torque.z]
    frame: tool
    stamp: {secs: .CartesianWrench.header.stamp.secs, nsecs: .CartesianWrench.header.stamp.nsecs}
  position:
    fields: [.CartesianPose.pose.position.x, .CartesianPose.pose.position.y,
             .CartesianPose.pose.position.z]
    stamp: {secs: .CartesianPose.header.stamp.secs, nsecs: .CartesianPose.header.stamp.nsecs}
  orientation:
    kind: quat_xyzw
    fields: [.CartesianPose.pose.orientation.x, .CartesianPose.pose.orientation.y,
             .CartesianPose.pose.orientation.z, .CartesianPose.pose.orientation.w]
    stamp: {secs: .CartesianPose.header.stamp.secs, nsecs: .CartesianPose.header.stamp.nsecs}
velocity: {source: pose, savgol_window_s: 0.09, savgol_order: 2}
