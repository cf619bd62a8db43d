"""Wiping surfaces of the cell: their MJCF bodies and the nominal shape the reference path follows.

Every surface is centred on the workspace point (`CENTER_X`, `CENTER_Y`) with its top at
`TOP_Z` there (world frame, metres). The nominal height h(x, y) and its gradient are what a
demonstration on that surface would give the movement primitive; unmodelled parts (the threshold's
step, a moving or dropping table) are left to the force controller.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from sim_collect.errors import SceneError

CENTER_X = 0.52
CENTER_Y = 0.0
TOP_Z = 0.15
TABLE_HALF_X = 0.25
TABLE_HALF_Y = 0.35
TABLE_HALF_Z = 0.02

# The table cut short at a chamfered side edge (`sim_collect.table_edge`, flat only):
EDGE_KEY = "edge_y"  # Surface.extra key: world y [m] of the cut edge
EDGE_ANGLE_DEG = 60.0  # the chamfer face below the horizontal
# Sliding friction of the chamfer (a smooth, lacquered edge): a sponge pushed sideways slides up
# a face steeper than 45 degrees only below friction 1 / tan(angle) (0.58 at 60 degrees).
EDGE_FRICTION = 0.2
EDGE_DEPTH = 0.09  # m: the chamfer falls this far below the table top
EDGE_PLATE_HALF = 0.005  # m: half thickness of the chamfer plate

SURFACE_KINDS: tuple[str, ...] = ("flat", "slope", "step", "concave", "convex", "moving")

# Collision bits: robot geoms collide with the environment, the environment not with itself,
# except the free tray with the table and the floor.
ROBOT_CONTYPE, ROBOT_CONAFFINITY = 2, 1
ENV_CONTYPE, ENV_CONAFFINITY = 1, 6
TRAY_CONTYPE, TRAY_CONAFFINITY = 5, 6


@dataclass(frozen=True)
class Surface:
    """One wiping surface.

    kind: one of SURFACE_KINDS. friction: sliding friction coefficient of the surface.
    angle_deg: slope angle about the world y axis (slope only, 0-20 degrees).
    step_height: height of the threshold across the path in metres (step only, 0.01-0.02).
    radius: radius of the concave or convex cylinder in metres (axis along world y).
    drive_amplitude, drive_period: the moving table's sinusoidal slide along y [m, s].
    drop: whether the table hangs on a vertical slide that a scenario can drop.
    extra: EDGE_KEY -> world y [m] of a chamfered side edge the flat table is cut short at
    (`table_edge`); empty otherwise.
    """

    kind: str = "flat"
    friction: float = 0.4
    angle_deg: float = 15.0
    step_height: float = 0.015
    radius: float = 0.6
    drive_amplitude: float = 0.04
    drive_period: float = 5.0
    drop: bool = False
    extra: dict[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.kind not in SURFACE_KINDS:
            raise SceneError(f"surface {self.kind!r} is unknown (have: {', '.join(SURFACE_KINDS)})")
        if not 0.0 < self.friction < 2.0:
            raise SceneError(f"surface {self.kind}: friction {self.friction} is not in (0, 2)")
        if self.kind == "slope" and not 0.0 <= self.angle_deg <= 20.0:
            raise SceneError(f"surface slope: angle_deg {self.angle_deg} is not in [0, 20]")
        if self.kind == "step" and not 0.005 <= self.step_height <= 0.03:
            raise SceneError(
                f"surface step: step_height {self.step_height} m is not in [0.005, 0.03]"
            )
        if self.kind in ("concave", "convex") and not 0.3 <= self.radius <= 3.0:
            raise SceneError(f"surface {self.kind}: radius {self.radius} m is not in [0.3, 3]")
        unknown = sorted(set(self.extra) - {EDGE_KEY})
        if unknown:
            raise SceneError(f"surface {self.kind}: unknown extra {', '.join(unknown)}")
        if EDGE_KEY in self.extra:
            edge = self.extra[EDGE_KEY] - CENTER_Y
            if self.kind != "flat" or self.drive_axis is not None:
                raise SceneError(f"surface {self.kind}: a table edge needs the fixed flat table")
            if not 0.05 <= abs(edge) < TABLE_HALF_Y:
                raise SceneError(
                    f"surface flat: edge_y {self.extra[EDGE_KEY]} m is not 0.05-{TABLE_HALF_Y} m "
                    "from the centre"
                )

    @property
    def drive_axis(self) -> str | None:
        """Axis of the table's driven slide: "y" for the moving table, "z" if it can drop."""
        if self.kind == "moving":
            return "y"
        return "z" if self.drop else None

    def height(self, x: float, y: float) -> float:
        """Nominal surface height [m] at world (x, y), for the reference path."""
        dx = x - CENTER_X
        if self.kind == "slope":
            return TOP_Z + math.tan(math.radians(self.angle_deg)) * dx
        if self.kind == "concave":
            dx = max(-0.95 * self.radius, min(0.95 * self.radius, dx))
            return TOP_Z + self.radius - math.sqrt(self.radius**2 - dx * dx)
        if self.kind == "convex":
            dx = max(-0.95 * self.radius, min(0.95 * self.radius, dx))
            return TOP_Z - self.radius + math.sqrt(self.radius**2 - dx * dx)
        return TOP_Z

    def slope_x(self, x: float, y: float) -> float:
        """dh/dx of the nominal surface at world (x, y) (dh/dy is 0 on every surface)."""
        dx = x - CENTER_X
        if self.kind == "slope":
            return math.tan(math.radians(self.angle_deg))
        if self.kind in ("concave", "convex"):
            dx = max(-0.95 * self.radius, min(0.95 * self.radius, dx))
            s = dx / math.sqrt(self.radius**2 - dx * dx)
            return s if self.kind == "concave" else -s
        return 0.0

    def height_and_slope(
        self, x: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Vectorised `height` and `slope_x` at world x (M,) [m] (neither depends on y)."""
        dx = np.asarray(x, dtype=np.float64) - CENTER_X
        if self.kind == "slope":
            g = math.tan(math.radians(self.angle_deg))
            return TOP_Z + g * dx, np.full(dx.shape, g)
        if self.kind in ("concave", "convex"):
            r = self.radius
            dx = np.clip(dx, -0.95 * r, 0.95 * r)
            root = np.sqrt(r * r - dx * dx)
            if self.kind == "concave":
                return TOP_Z + r - root, dx / root
            return TOP_Z - r + root, -dx / root
        return np.full(dx.shape, TOP_Z), np.zeros(dx.shape)

    def normal(self, x: float, y: float) -> tuple[float, float, float]:
        """Unit outward normal (world) of the nominal surface at (x, y)."""
        g = self.slope_x(x, y)
        n = math.sqrt(1.0 + g * g)
        return (-g / n, 0.0, 1.0 / n)

    def mjcf(self) -> str:
        """MJCF of the surface body (a child of worldbody), with its geoms named surface*."""
        fr = f'friction="{self.friction:.4f} 0.005 0.0001"'
        col = f'contype="{ENV_CONTYPE}" conaffinity="{ENV_CONAFFINITY}"'
        rgba = 'rgba="0.55 0.45 0.35 1"'
        geoms: list[str] = []
        if EDGE_KEY in self.extra:
            geoms.extend(_edge_table(self.extra[EDGE_KEY] - CENTER_Y))
        elif self.kind in ("flat", "moving"):
            geoms.append(
                _box("surface", 0.0, 0.0, -TABLE_HALF_Z, TABLE_HALF_X, TABLE_HALF_Y, TABLE_HALF_Z)
            )
        elif self.kind == "slope":
            a = math.radians(self.angle_deg)
            # Tilt about +y by -a so that the top rises along +x; centre the top on TOP_Z.
            cz, sx = -TABLE_HALF_Z * math.cos(a), TABLE_HALF_Z * math.sin(a)
            q = (math.cos(-a / 2), 0.0, math.sin(-a / 2), 0.0)
            geoms.append(
                _box(
                    "surface",
                    sx,
                    0.0,
                    cz,
                    TABLE_HALF_X / math.cos(a),
                    TABLE_HALF_Y,
                    TABLE_HALF_Z,
                    q,
                )
            )
        elif self.kind == "step":
            geoms.append(
                _box("surface", 0.0, 0.0, -TABLE_HALF_Z, TABLE_HALF_X, TABLE_HALF_Y, TABLE_HALF_Z)
            )
            geoms.extend(_threshold(self.step_height))
        elif self.kind in ("concave", "convex"):
            geoms.extend(_arc(self.kind, self.radius))
        body_pos = f"{CENTER_X} {CENTER_Y} {TOP_Z}"
        joint, gravcomp = "", ""
        if self.drive_axis == "y":
            joint = (
                '<joint name="table_slide" type="slide" axis="0 1 0" range="-0.2 0.2" '
                'damping="50"/>'
            )
        elif self.drive_axis == "z":
            joint = (
                '<joint name="table_slide" type="slide" axis="0 0 1" range="-0.15 0.02" '
                'damping="50"/>'
            )
            # The lift's servo carries the table's weight (gravity feed-forward): without it
            # the 8 kg table sagged 2.0 mm on its 40 kN/m servo, so every drop-slide episode
            # wiped 2 mm below the nominal surface the reference path follows (and below the
            # fixed tables calibration sees), and coming off a step read as an unexplained
            # contact loss (fresh contact_loss seed 4 600 069: 12 alarms before the drop).
            gravcomp = ' gravcomp="1"'
        inertial = '<inertial pos="0 0 -0.02" mass="8" diaginertia="0.4 0.3 0.6"/>' if joint else ""
        body = "\n".join(g.format(fr=fr, col=col, rgba=rgba) for g in geoms)
        return f'<body name="surface" pos="{body_pos}"{gravcomp}>{joint}{inertial}\n{body}\n</body>'


def _box(
    name: str,
    x: float,
    y: float,
    z: float,
    hx: float,
    hy: float,
    hz: float,
    quat: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0),
) -> str:
    q = " ".join(f"{v:.6f}" for v in quat)
    return (
        f'<geom name="{name}" type="box" pos="{x:.6f} {y:.6f} {z:.6f}" '
        f'size="{hx:.6f} {hy:.6f} {hz:.6f}" quat="{q}" {{fr}} {{col}} {{rgba}}/>'
    )


def _edge_table(edge: float) -> list[str]:
    """The flat table cut at y = edge (body frame, m) and a chamfer plate whose top face falls
    from the top's edge outward at EDGE_ANGLE_DEG to EDGE_DEPTH (its inner part lies inside the
    slab, so the top and the chamfer meet without a step)."""
    side = 1.0 if edge > 0.0 else -1.0
    far = -side * TABLE_HALF_Y
    top = _box(
        "surface",
        0.0,
        0.5 * (edge + far),
        -TABLE_HALF_Z,
        TABLE_HALF_X,
        0.5 * abs(edge - far),
        TABLE_HALF_Z,
    )
    a = math.radians(EDGE_ANGLE_DEG)
    half_len = 0.5 * EDGE_DEPTH / math.sin(a)
    # Midpoint of the top face's line, less the half thickness along its normal (s sin a, cos a).
    cy = edge + side * half_len * math.cos(a) - EDGE_PLATE_HALF * side * math.sin(a)
    cz = -half_len * math.sin(a) - EDGE_PLATE_HALF * math.cos(a)
    phi = -side * a  # about x: the plate's y axis along the fall (side cos a, -sin a)
    q = (math.cos(phi / 2), math.sin(phi / 2), 0.0, 0.0)
    plate = _box("surface_edge", 0.0, cy, cz, TABLE_HALF_X, half_len, EDGE_PLATE_HALF, q)
    plate = plate.replace("{fr}", f'friction="{EDGE_FRICTION:.4f} 0.005 0.0001"')
    return [top, plate]


STEP_PLATEAU_HALF = 0.02  # m: half width (along x) of the step's plateau
STEP_RAMP_DEG = 25.0


def step_half_width(height: float) -> float:
    """Half width [m] along x of the step's threshold, ramps included (centred on CENTER_X)."""
    return STEP_PLATEAU_HALF + height / math.tan(math.radians(STEP_RAMP_DEG))


def _threshold(height: float) -> list[str]:
    """A plateau of `height` across the path (along y) at the centre, with 25-degree ramps."""
    a = math.radians(STEP_RAMP_DEG)
    plateau_half = STEP_PLATEAU_HALF
    ramp_len = height / math.sin(a)
    geoms = [_box("surface_step", 0.0, 0.0, height / 2, plateau_half, TABLE_HALF_Y, height / 2)]
    for side in (-1.0, 1.0):
        # A thin box whose top face runs from the table to the plateau's edge.
        hz = 0.004
        cx = side * (plateau_half + 0.5 * ramp_len * math.cos(a)) - side * hz * math.sin(a)
        cz = 0.5 * height - hz * math.cos(a)
        ang = side * a
        q = (math.cos(ang / 2), 0.0, math.sin(ang / 2), 0.0)
        geoms.append(
            _box(
                f"surface_ramp{'p' if side > 0 else 'n'}",
                cx,
                0.0,
                cz,
                0.5 * ramp_len + 0.002,
                TABLE_HALF_Y,
                hz,
                q,
            )
        )
    return geoms


def _arc(kind: str, radius: float, n_seg: int = 24, half_width: float = 0.2) -> list[str]:
    """Box segments approximating a cylinder patch (axis along y) over |x| <= half_width."""
    half_angle = math.asin(min(0.95, half_width / radius))
    seg = 2.0 * half_angle / n_seg
    hx = radius * math.tan(seg / 2) * 1.15
    hz = 0.01
    geoms = []
    for i in range(n_seg):
        th = -half_angle + (i + 0.5) * seg
        if kind == "concave":
            # Centre of curvature above the surface at (0, radius); segment tops on the circle.
            cx = radius * math.sin(th) + hz * math.sin(th)
            cz = radius - radius * math.cos(th) - hz * math.cos(th)
            ang = -th
        else:
            cx = radius * math.sin(th) - hz * math.sin(th)
            cz = -radius + radius * math.cos(th) - hz * math.cos(th)
            ang = th
        q = (math.cos(ang / 2), 0.0, math.sin(ang / 2), 0.0)
        geoms.append(_box(f"surface{i:02d}", cx, 0.0, cz, hx, TABLE_HALF_Y, hz, q))
    return geoms
