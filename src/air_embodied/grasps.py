"""Pick, turn and place: grasps on the observed object and the motion that turns it onto a side.

Pure geometry, free of MuJoCo (the counterpart of ``primitives`` for a parallel gripper).
Everything is in the world frame (z up, metres), computed from what the robot observed:
the object's point cloud and the table height; never the mesh or the true pose.

The grasp is taken from above: the fingers open around the object, come down on both
sides of it and close along a horizontal axis g at the height where the object is
widest between them (an antipodal pair on its observed surface). Lifted clear of the
table, the object is turned about g and put down, so that the face it stood on faces
sideways. A turn of exactly 90 degrees would end with the gripper horizontal and its
body (4 cm about the tool axis, like the Robotiq 2F-85's) below the grasp on a squat
object, in the table; the turn is therefore 90 - beta degrees, the smallest beta (in
steps of 10) that keeps the body clear, and the object, put down tilted by that much on
an edge of its new face, falls the rest of the way onto it when the fingers open.
A turn of 180 degrees (upside down) would need the grasp from the side, below which the
body of the gripper leaves no room on an object lower than about 10 cm.

Tool frames (``TCP`` poses): z is the approach axis, x the axis the fingers close along,
the origin between the fingertips (``world.sim.TCP_OFFSET`` from the flange).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from .geometry import axis_angle, make_pose, rotation_about, transform_points


@dataclass(frozen=True)
class GripperGeometry:
    """A parallel gripper as the planner sees it (defaults: the Robotiq 2F-85 of the world).

    max_opening: between the pads fully open, m; margin: kept free on each side of the
    object while the open fingers come down; pad_length: the pads' length along the tool
    z, ending at the TCP; finger_width: the fingers' extent across the closing axis (tool
    y); body: boxes (lo [3], hi [3], tool frame) holding the fingers' linkage and the base;
    tip_clearance: the fingertips stay this far above the table at the grasp."""

    max_opening: float = 0.085
    margin: float = 0.002
    pad_length: float = 0.035
    finger_width: float = 0.028
    body: tuple = (
        ((-0.075, -0.011, -0.06), (0.075, 0.011, 0.001)),  # the pads and fingertips (fingers open)
        ((-0.075, -0.019, -0.105), (0.075, 0.019, -0.039)),  # the fingers and their linkage
        ((-0.042, -0.038, -0.16), (0.042, 0.038, -0.059)),  # the gripper's base
    )
    tip_clearance: float = 0.012

    @property
    def max_width(self) -> float:
        """The widest object the fingers can close on, m."""
        return self.max_opening - 2 * self.margin

    def corners(self) -> np.ndarray:
        """[8*len(body),3] corners of the body boxes, tool frame."""
        out = []
        for lo, hi in self.body:
            for i in range(8):
                out.append([(hi if i >> k & 1 else lo)[k] for k in range(3)])
        return np.asarray(out, dtype=np.float64)


GRIPPER = GripperGeometry()
TURN_STEP_DEG = 30.0  # the turn is executed in steps of at most this (the object stays near its planned arc)
BETA_STEP_DEG = 10.0
MAX_BETA_DEG = 40.0  # a turn smaller than 50 degrees does not put the object on a side
LIFT_CLEARANCE = 0.04  # m between the turning object and the table
STANDOFF = 0.1  # m above the grasp from which the fingers come down ...
STANDOFF_ABOVE_TOP = 0.05  # ... and at least this far above the object's top
PLACE_ABOVE = 0.01  # m above the estimated touch-down where the slow descent starts
PLACE_BELOW = 0.015  # m below it where the descent ends if the object has not touched
RETREAT = (0.02, 0.07)  # m back along the tool axis and up, after opening (the open fingers slide up off the object)
MAX_CONTACT_DEG = 20.0  # a pad meeting the surface more obliquely than this (friction cone, mu ~ 0.4) is refused
BODY_CLEARANCE = 0.003  # m between the gripper's body and the table at the lowest place pose


@dataclass(frozen=True)
class Grasp:
    """pose [4,4]: the TCP at the grasp (world; z down, x the closing axis g); center [3]:
    between the pads' centres; width: the object between the fingers along g, m;
    quality 0..1: how squarely and fully the pads meet the observed surface (the worse
    side); top: the highest observed point between the fingers (world z, m)."""

    pose: np.ndarray
    center: np.ndarray
    width: float
    quality: float
    top: float

    @property
    def axis(self) -> np.ndarray:
        return self.pose[:3, 0]


@dataclass(frozen=True)
class Reorientation:
    """One planned pick, turn and place.

    waypoints [M,4,4] TCP poses (world) and ``phases`` (one name per waypoint:
    "standoff", "grasp", "lift", "turn", "place", "descend", "retreat"); turn_deg: the
    signed turn about the grasp axis; motion [4,4]: the planned rigid motion of the object
    (world; after = motion @ before); bottom_normal [3]: where the face it stood on will
    face; expected_up [3]: where its up axis will point; exposure 0..1 and score (higher
    is better, ``reorientations``)."""

    grasp: Grasp
    turn_deg: float
    waypoints: np.ndarray
    phases: tuple[str, ...]
    motion: np.ndarray
    bottom_normal: np.ndarray
    expected_up: np.ndarray
    exposure: float
    score: float = 0.0
    notes: dict = field(default_factory=dict)

    @property
    def place_center(self) -> np.ndarray:
        """[3] where the grasp centre is put down (world): the object's new place."""
        return transform_points(self.motion, self.grasp.center[None])[0]


def support_points(points: np.ndarray, table_z: float) -> np.ndarray:
    """The observed points [N,3] and the corners of their footprint on the table (the face
    an object stands on is never seen, but it is there): what may touch the table after a
    turn."""
    from .perception.object import estimate_from_points

    est = estimate_from_points(points, np.zeros_like(points), support_z=table_z)
    R, c = est.obb_pose[:3, :3], est.obb_pose[:3, 3]
    hx, hy = est.obb_extents[0] / 2, est.obb_extents[1] / 2
    corners = [c + R @ [sx * hx, sy * hy, 0.0] for sx in (-1, 1) for sy in (-1, 1)]
    corners = np.array([[p[0], p[1], table_z] for p in corners])
    return np.concatenate([points, corners])


def top_grasps(
    points: np.ndarray, table_z: float, gripper: GripperGeometry = GRIPPER, yaws: int = 12
) -> tuple[list[Grasp], str]:
    """Grasps from above on an object observed as ``points`` [N,3] (world), best first,
    and why there are none when the list is empty.

    For each closing axis (``yaws`` directions over 180 degrees) and three places along
    the other horizontal axis (the middle and a quarter of the object's length either
    side), the fingers' slab (``finger_width`` wide) must hold the whole object above the
    fingertips within ``max_width``; the pads go to the height where the slab is widest
    (the fingertips at least ``tip_clearance`` above the table). ``quality``: for each
    side, the share of a 3 x 3 grid over the pad that holds an observed point within 4 mm
    of the side's extreme; the lower of the two."""
    pts = np.asarray(points, dtype=np.float64)
    if len(pts) < 20:
        return [], f"too few observed points ({len(pts)}) to plan a grasp"
    top = float(pts[:, 2].max())
    if top - table_z < gripper.tip_clearance + 0.01:
        return [], f"the object is {100 * (top - table_z):.1f} cm high: too low for the fingers to close on"
    c_xy = np.median(pts[:, :2], axis=0)
    narrowest, oblique = math.inf, 0
    out: list[Grasp] = []
    half_w = gripper.finger_width / 2
    for k in range(yaws):
        a = math.pi * k / yaws
        g = np.array([math.cos(a), math.sin(a), 0.0])
        d = np.array([-g[1], g[0], 0.0])
        u, v = (pts[:, :2] - c_xy) @ g[:2], (pts[:, :2] - c_xy) @ d[:2]
        length = float(np.ptp(v))
        for off in (0.0, -length / 4, length / 4):
            slab = np.abs(v - off) < half_w
            if slab.sum() < 10:
                continue
            z = pts[slab, 2]
            us, vs = u[slab], v[slab] - off
            tip = _pad_height(us, z, table_z, top, gripper) - gripper.pad_length / 2
            above = z >= tip
            if above.sum() < 10:
                continue
            lo_u, hi_u = float(us[above].min()), float(us[above].max())
            width = hi_u - lo_u
            narrowest = min(narrowest, width)
            if width > gripper.max_width:
                continue
            pad = above & (z <= tip + gripper.pad_length)
            sides = [_contact(us[pad], vs[pad], z[pad] - tip, s, half_w, gripper.pad_length) for s in (-1, 1)]
            if any(q is None or q[1] > MAX_CONTACT_DEG for q in sides):
                oblique += 1  # a side the pad would not meet squarely: the object would be squeezed out
                continue
            quality = min(q[0] * math.cos(math.radians(q[1])) for q in sides)
            center_xy = c_xy + g[:2] * (lo_u + hi_u) / 2 + d[:2] * off
            center = np.array([*center_xy, tip + gripper.pad_length / 2])
            # tool: z down, x = g, y = z x x
            R = np.stack([g, np.cross([0.0, 0.0, -1.0], g), [0.0, 0.0, -1.0]], axis=1)
            out.append(Grasp(make_pose(R, [*center_xy, tip]), center, width, quality, float(z.max())))
    if not out:
        if narrowest > gripper.max_width:
            return [], (
                f"the object is at least {narrowest * 1000:.0f} mm wide between the fingers wherever they close; "
                f"the gripper takes {gripper.max_width * 1000:.0f} mm"
            )
        if oblique:
            return [], (
                f"where the object fits between the fingers ({oblique} places), a pad would meet its surface more "
                f"than {MAX_CONTACT_DEG:.0f} deg from square and squeeze it out"
            )
        return [], "no pair of observed surfaces for the pads to close on"
    return sorted(out, key=lambda g_: -g_.quality), ""


def _pad_height(u: np.ndarray, z: np.ndarray, table_z: float, top: float, gripper: GripperGeometry) -> float:
    """Height of the pads' centre for a slab of points (u along the closing axis, z up): the
    height where the object is widest between the fingers (within 2 mm), the one nearest
    its middle among those, and the fingertips at least ``tip_clearance`` above the table."""
    edges = np.linspace(table_z, top, 9)
    width = np.zeros(8)
    for k in range(8):
        sel = (z >= edges[k]) & (z < edges[k + 1])
        width[k] = float(np.ptp(u[sel])) if sel.sum() > 2 else 0.0
    mids = 0.5 * (edges[:-1] + edges[1:])
    wide = np.flatnonzero(width >= width.max() - 0.002)
    zc = float(mids[wide[np.argmin(np.abs(mids[wide] - 0.5 * (table_z + top)))]])
    return max(zc, table_z + gripper.tip_clearance + gripper.pad_length / 2)


def _contact(u, v, z, side: int, half_w: float, pad_length: float, cells: int = 4) -> tuple[float, float] | None:
    """How a pad closing from ``side`` (-1: from low u, +1: from high u) meets the observed
    surface: (coverage, angle deg) or None when it meets none. Over a ``cells`` x ``cells``
    grid on the pad (v across the finger, z along it), the surface is the outermost point
    of each cell; coverage: the share of cells holding one; angle: between the closing
    axis and the normal of the plane fitted through them (0: the pad lies flat on it)."""
    iv = np.clip(((v + half_w) / (2 * half_w) * cells).astype(int), 0, cells - 1)
    iz = np.clip((z / pad_length * cells).astype(int), 0, cells - 1)
    cell = iv * cells + iz
    best: dict[int, int] = {}
    for k, c in enumerate(cell.tolist()):
        if c not in best or side * u[k] > side * u[best[c]]:
            best[c] = k
    if len(best) < 3:
        return None
    idx = np.array(list(best.values()))
    outer = side * u[idx].max() if side > 0 else -u[idx].min()
    near = idx[np.abs(side * u[idx] - outer) < 0.01]  # the surface the pad meets first, not a step behind it
    if len(near) < 3:
        return None
    A = np.stack([np.ones(len(near)), v[near], z[near]], axis=1)
    coef, *_ = np.linalg.lstsq(A, u[near], rcond=None)
    angle = math.degrees(math.atan(math.hypot(coef[1], coef[2])))
    return len(near) / cells**2, angle


def reorientation(
    grasp: Grasp,
    turn_sign: int,
    hull: np.ndarray,
    table_z: float,
    gripper: GripperGeometry = GRIPPER,
) -> tuple[Reorientation | None, str]:
    """The pick, turn by ``turn_sign`` x (90 - beta) degrees about the grasp axis and place
    for ``grasp`` (see the module docstring), or None and why not. ``hull``: what of the
    object may touch the table once turned (``support_points`` of the observed cloud, world)."""
    c = grasp.center
    g = grasp.axis
    r_max = float(np.linalg.norm(hull - c, axis=1).max())
    lift = max(0.0, r_max - (c[2] - table_z)) + LIFT_CLEARANCE
    up = make_pose(t=[0.0, 0.0, lift])
    body = gripper.corners()
    beta = 0.0
    while beta <= MAX_BETA_DEG:
        theta = math.radians(turn_sign * (90.0 - beta))
        turn = rotation_about(g, theta, c)
        low = float(transform_points(turn, hull)[:, 2].min())
        motion = make_pose(t=[0.0, 0.0, table_z - low]) @ turn  # the object turned and resting on the table
        place = motion @ grasp.pose
        lowest = place.copy()
        lowest[2, 3] -= PLACE_BELOW
        if float(transform_points(lowest, body)[:, 2].min()) >= table_z + BODY_CLEARANCE:
            break
        beta += BETA_STEP_DEG
    else:
        return None, f"the gripper's body would touch the table when it puts the object down (turn {turn_sign:+d})"
    n = max(1, math.ceil(abs(math.degrees(theta)) / TURN_STEP_DEG))
    turning = [up @ rotation_about(g, theta * k / n, c) @ grasp.pose for k in range(1, n + 1)]
    above = make_pose(t=[0.0, 0.0, PLACE_ABOVE]) @ place
    rise = max(STANDOFF, grasp.top + STANDOFF_ABOVE_TOP - grasp.pose[2, 3])
    standoff = make_pose(t=[0.0, 0.0, rise]) @ grasp.pose
    back = make_pose(t=[0.0, 0.0, RETREAT[1]]) @ place @ make_pose(t=[0.0, 0.0, -RETREAT[0]])
    wps = np.stack([standoff, grasp.pose, up @ grasp.pose, *turning, above, lowest, back])
    phases = ("standoff", "grasp", "lift", *(["turn"] * n), "place", "descend", "retreat")
    R = axis_angle(g, theta)
    return Reorientation(
        grasp=grasp,
        turn_deg=math.degrees(theta),
        waypoints=wps,
        phases=phases,
        motion=motion,
        bottom_normal=R @ [0.0, 0.0, -1.0],
        expected_up=R @ [0.0, 0.0, 1.0],
        exposure=0.0,
        notes={"beta_deg": beta, "lift_m": lift},
    ), ""


def exposure(normal: np.ndarray, view_dirs: np.ndarray | None) -> float:
    """How well the views in ``view_dirs`` [K,3] (unit, from the object towards cameras the
    robot can reach) see a face with outward ``normal``: the mean of max(0, cos) over
    them; with none given, the face's elevation alone (an upward face is seen best)."""
    n = np.asarray(normal, dtype=np.float64)
    if view_dirs is None or len(view_dirs) == 0:
        return float(np.clip(0.5 + 0.5 * n[2], 0.0, 1.0))
    return float(np.clip(np.asarray(view_dirs) @ n, 0.0, None).mean())


def reorientations(
    points: np.ndarray,
    table_z: float,
    view_dirs: np.ndarray | None = None,
    base_xy=(0.0, 0.0),
    gripper: GripperGeometry = GRIPPER,
) -> tuple[list[Reorientation], str]:
    """Every feasible pick-turn-place of the object observed as ``points`` [N,3] (world),
    best first, and why there is none when the list is empty.

    score = exposure of the face it stood on (``exposure``, over ``view_dirs``) + 0.5 grasp
    quality + 0.1 x (the gripper ends pointing away from the robot at ``base_xy``, -1..1:
    the arm's natural reach, where turning towards it folds the wrist onto itself) - 0.1 x
    beta / 40 degrees. Whether the robot can execute a candidate is for its own check
    (``World.tcp_reachable``), in this order."""
    grasps, why = top_grasps(points, table_z, gripper)
    if not grasps:
        return [], why
    c = np.median(points, axis=0)
    to_base = np.array([*(np.asarray(base_xy, float) - c[:2]), 0.0])
    to_base /= max(float(np.linalg.norm(to_base)), 1e-9)
    hull = support_points(points, table_z)
    out, reasons = [], []
    for gr in grasps:
        for sign in (1, -1):
            r, why = reorientation(gr, sign, hull, table_z, gripper)
            if r is None:
                reasons.append(why)
                continue
            e = exposure(r.bottom_normal, view_dirs)
            away = -float(r.waypoints[-1][:3, 2] @ to_base)
            score = e + 0.5 * gr.quality + 0.1 * away - 0.1 * r.notes["beta_deg"] / 40
            out.append(replace(r, exposure=e, score=score))
    if not out:
        return [], reasons[0] if reasons else "no reorientation"
    return sorted(out, key=lambda r: -r.score), ""
