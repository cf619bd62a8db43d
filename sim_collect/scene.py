"""The MuJoCo wiping cell: a 7-DOF torque-controlled arm with an F/T sensor and a sponge, a surface.

The arm has Franka-Panda-like kinematics (link offsets 0.333/0.316/0.0825/0.384/0.088/0.107 m),
link masses and inertias of that order, joint limits, joint damping, rotor armature and motor
torque limits (87 N*m on joints 1-4, 12 N*m on 5-7); collision geometry is capsules. At the flange
sits a 6-axis F/T sensor (site `ft`), a holder and a sponge on a sprung slide (`sponge_slide`,
about 5 mm travel at 10 N). The tool frame (site `tool`) is the sponge's nominal contact point,
its z axis the tool axis pointing away from the flange. Physics runs at 1 kHz.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from sim_collect.surfaces import (
    CENTER_X,
    CENTER_Y,
    ENV_CONAFFINITY,
    ENV_CONTYPE,
    ROBOT_CONAFFINITY,
    ROBOT_CONTYPE,
    TOP_Z,
    TRAY_CONAFFINITY,
    TRAY_CONTYPE,
    Surface,
)

TIMESTEP = 0.001
N_JOINTS = 7
JOINT_NAMES: tuple[str, ...] = tuple(f"joint{i}" for i in range(1, N_JOINTS + 1))
TORQUE_LIMITS = np.array([87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0])
JOINT_LOWER = np.array([-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973])
JOINT_UPPER = np.array([2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973])
# A wiping posture over the table centre, also the null-space posture target.
Q_POSTURE = np.array([0.0, 0.05, 0.0, -2.3, 0.0, 2.35, 0.785])
SPONGE_STIFFNESS = 2000.0  # N/m
SPONGE_DAMPING = 15.0  # N*s/m
TOOL_LENGTH = 0.115  # flange to the sponge's nominal contact point [m]
PARKED_TRAY = (0.5, 0.9, -0.578)  # where the tray waits before it is placed
TRAY_HALF = (0.07, 0.05, 0.02)  # m, half sizes of the tray
HAND_HOME = (0.5, 0.9, 0.2)  # the forearm's body origin; its slides move it from here
HAND_KP = 400.0  # N/m, the person's arm stiffness toward where they want the forearm
HAND_FORCE = 60.0  # N, the most a person pushes with
HAND_TRAVEL = 0.4  # m: the person's forearm slides in over the table this far
HAND_SPEED = 0.3  # m/s
HAND_ARRIVAL_S = HAND_TRAVEL / HAND_SPEED  # s from the start of a blocking to the forearm in place

# (pos in parent, quat in parent, joint range, mass, com, diaginertia, capsules (fromto, radius))
_LINKS: tuple[tuple[str, str, int, float, str, str, tuple[tuple[str, float], ...]], ...] = (
    (
        "0 0 0.333",
        "1 0 0 0",
        0,
        4.97,
        "0.004 0.002 -0.05",
        "0.70 0.70 0.009",
        (("0 0 -0.19 0 0 -0.02", 0.06),),
    ),
    (
        "0 0 0",
        "1 -1 0 0",
        1,
        0.65,
        "-0.003 -0.029 0.004",
        "0.008 0.028 0.026",
        (("0 0 -0.05 0 0 0.05", 0.06), ("0 0 0 0 -0.2 0", 0.055)),
    ),
    (
        "0 -0.316 0",
        "1 1 0 0",
        2,
        3.23,
        "0.027 0.039 -0.066",
        "0.037 0.036 0.011",
        (("0 0 -0.15 0 0 -0.02", 0.055), ("0 0 0 0.0825 0 0", 0.05)),
    ),
    (
        "0.0825 0 0",
        "1 1 0 0",
        3,
        3.59,
        "-0.053 0.104 0.027",
        "0.026 0.020 0.028",
        (("0 0 -0.05 0 0 0.05", 0.055), ("-0.0825 0.05 0 -0.0825 0.2 0", 0.05)),
    ),
    (
        "-0.0825 0.384 0",
        "1 -1 0 0",
        4,
        1.23,
        "-0.012 0.041 -0.038",
        "0.035 0.029 0.009",
        (("0 0 -0.22 0 0 -0.06", 0.05), ("0 0.05 -0.02 0 0.08 -0.08", 0.035)),
    ),
    (
        "0 0 0",
        "1 1 0 0",
        5,
        1.67,
        "0.060 -0.014 0.011",
        "0.002 0.004 0.005",
        (("0 0 -0.03 0 0 0.02", 0.05), ("0 0 0 0.088 0 0", 0.045)),
    ),
    (
        "0.088 0 0",
        "1 1 0 0",
        6,
        0.74,
        "0.010 -0.004 0.062",
        "0.012 0.010 0.005",
        (("0 0 0 0 0 0.08", 0.045),),
    ),
)
_DAMPING = (2.0, 2.0, 2.0, 2.0, 0.5, 0.5, 0.5)
_ARMATURE = (0.2, 0.2, 0.15, 0.15, 0.05, 0.05, 0.05)


@dataclass(frozen=True)
class SceneOptions:
    """What the scenario adds to the cell: a free tray, a person's forearm on slides."""

    tray: bool = False
    hand: bool = False


def arm_mjcf() -> str:
    """MJCF of the arm, F/T sensor and sponge (nested bodies under worldbody)."""
    col = f'contype="{ROBOT_CONTYPE}" conaffinity="{ROBOT_CONAFFINITY}"'
    parts = [
        '<body name="link0" pos="0 0 0">',
        f'<geom type="capsule" fromto="0 0 0.02 0 0 0.22" size="0.07" {col} rgba=".9 .9 .9 1"/>',
    ]
    for i, (pos, quat, j, mass, com, inertia, caps) in enumerate(_LINKS, start=1):
        parts.append(f'<body name="link{i}" pos="{pos}" quat="{quat}">')
        parts.append(f'<inertial pos="{com}" mass="{mass}" diaginertia="{inertia}"/>')
        parts.append(
            f'<joint name="joint{i}" range="{JOINT_LOWER[j]} {JOINT_UPPER[j]}" '
            f'damping="{_DAMPING[j]}" armature="{_ARMATURE[j]}"/>'
        )
        for fromto, r in caps:
            parts.append(
                f'<geom type="capsule" fromto="{fromto}" size="{r}" {col} rgba=".9 .9 .9 1"/>'
            )
    # Flange: F/T sensor body with holder; the sponge slides along the tool axis on a spring.
    parts.append(
        '<body name="ft_body" pos="0 0 0.107">'
        '<inertial pos="0 0 0.04" mass="0.35" diaginertia="0.0004 0.0004 0.0002"/>'
        '<site name="ft" pos="0 0 0" size="0.01"/>'
        f'<geom type="cylinder" pos="0 0 0.015" size="0.035 0.015" {col} rgba=".2 .2 .2 1"/>'
        f'<geom type="capsule" fromto="0 0 0.03 0 0 0.08" size="0.02" {col} rgba=".3 .3 .3 1"/>'
        f'<site name="tool" pos="0 0 {TOOL_LENGTH}" size="0.006" rgba="1 0 0 1"/>'
        '<body name="sponge" pos="0 0 0.1">'
        f'<joint name="sponge_slide" type="slide" axis="0 0 -1" range="-0.004 0.015" '
        f'stiffness="{SPONGE_STIFFNESS}" damping="{SPONGE_DAMPING}" armature="0.01"/>'
        '<geom name="sponge" type="ellipsoid" size="0.045 0.035 0.015" mass="0.05" '
        f'friction="0.05 0.005 0.0001" {col} rgba="1 .85 .2 1"/>'
        "</body></body>"
    )
    parts.extend("</body>" for _ in range(N_JOINTS + 1))
    return "\n".join(parts)


def scene_mjcf(surface: Surface, options: SceneOptions = SceneOptions()) -> str:
    """The full MJCF string of the cell for `surface` and the scenario's extras."""
    env = f'contype="{ENV_CONTYPE}" conaffinity="{ENV_CONAFFINITY}"'
    tray = ""
    if options.tray:
        tx, ty, tz = PARKED_TRAY
        tcol = f'contype="{TRAY_CONTYPE}" conaffinity="{TRAY_CONAFFINITY}"'
        tray = (
            f'<body name="tray" pos="{tx} {ty} {tz}"><freejoint name="tray_free"/>'
            '<inertial pos="0 0 0.01" mass="3" diaginertia="0.02 0.03 0.05"/>'
            f'<geom name="tray" type="box" size="{TRAY_HALF[0]} {TRAY_HALF[1]} {TRAY_HALF[2]}" '
            'friction="0.9 0.005 0.0001" solref="0.01 1" '
            f'{tcol} rgba=".3 .5 .8 1"/></body>'
        )
    hand = ""
    if options.hand:
        # A person's forearm: a gravity-compensated body on three slides, pushed toward its
        # target by force-limited position servos (a person yields; a kinematic body would not).
        hx, hy, hz = HAND_HOME
        joints = "".join(
            f'<joint name="hand_{ax}" type="slide" axis="{v}" damping="40"/>'
            for ax, v in (("x", "1 0 0"), ("y", "0 1 0"), ("z", "0 0 1"))
        )
        hand = (
            f'<body name="hand" pos="{hx} {hy} {hz}" gravcomp="1">{joints}'
            '<geom name="hand" type="capsule" fromto="0 -0.1 0 0 0.1 0" size="0.045" mass="2" '
            f'solref="0.01 1" {env} rgba=".9 .7 .6 1"/></body>'
        )
    actuators = "\n".join(
        f'<motor name="motor{i}" joint="joint{i}" gear="1" ctrllimited="true" '
        f'ctrlrange="{-TORQUE_LIMITS[i - 1]} {TORQUE_LIMITS[i - 1]}"/>'
        for i in range(1, N_JOINTS + 1)
    )
    if surface.drive_axis is not None:
        # Stiff position servo on the table's slide (a driven slide).
        actuators += (
            '\n<general name="table_drive" joint="table_slide" gainprm="40000" biastype="affine" '
            'biasprm="0 -40000 -1500" ctrllimited="false"/>'
        )
    if options.hand:
        actuators += "".join(
            f'\n<position name="hand_{ax}" joint="hand_{ax}" kp="{HAND_KP}" '
            f'forcerange="{-HAND_FORCE} {HAND_FORCE}"/>'
            for ax in ("x", "y", "z")
        )
    return f"""
<mujoco model="forcewatch_wiping_cell">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{TIMESTEP}" integrator="implicitfast" iterations="30" ls_iterations="10"
          cone="elliptic" gravity="0 0 -9.81"/>
  <size memory="4M"/>
  <default><geom condim="3" solref="0.004 1" solimp="0.95 0.99 0.001"/></default>
  <worldbody>
    <light pos="0.5 0 1.5" dir="0 0 -1"/>
    <geom name="floor" type="plane" pos="0 0 -0.6" size="2 2 0.1" contype="1" conaffinity="4"/>
    {arm_mjcf()}
    {surface.mjcf()}
    {tray}
    {hand}
    <site name="workspace" pos="{CENTER_X} {CENTER_Y} {TOP_Z}" size="0.005"/>
  </worldbody>
  <actuator>
{actuators}
  </actuator>
  <sensor>
    <force name="ft_force" site="ft"/>
    <torque name="ft_torque" site="ft"/>
  </sensor>
</mujoco>
"""


def build_model(surface: Surface, options: SceneOptions = SceneOptions()) -> mujoco.MjModel:
    """Compile the cell for `surface` into an MjModel (1 kHz)."""
    return mujoco.MjModel.from_xml_string(scene_mjcf(surface, options))
