"""A scripted pick-and-place expert on privileged simulator state (LIBERO pick/place tasks).

It reads the target object and the container from ``env.obj_of_interest``, measures their
collision geometry in the world, and drives the OSC_POSE controller with a state machine:
approach above the object, descend, close, lift, carry above the container, lower, release.
A failed grasp (the object did not rise with the hand) opens the gripper and starts again
(the regrasp branch), so demonstrations also show how to recover.

Control facts of LIBERO's Panda (OSC_POSE, ``control_delta``): one action unit moves the
position goal 5 cm and the orientation goal 0.5 rad; the gripper is -1 open, +1 close. The
frame the controller servos is the ``gripper0_grip_site`` (``robot0_eef_quat`` is rotated 90
degrees in yaw from it), so orientation errors are taken on that site's rotation matrix. With
the default grasp orientation the fingers close along world y.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

POS_GAIN = 20.0  # action per metre of position error (clipped): 5 cm error -> full action
ROT_LIMIT = 0.5  # rad per action unit
GRIP_SITE = "gripper0_grip_site"
# Grip-site rotation (columns: site axes in world) with the fingers pointing down, closing along world y.
DOWN = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
CLOSE_STEPS = 12
RELEASE_STEPS = 10
HOVER = 0.10  # approach height above the grasp point
LIFT = 0.16  # lift height above the grasp point (and carry clearance)
XY_TOL = 0.004  # cans need ~4 mm alignment (6.6 cm gap around 6.3 cm)
MEASURE_STEPS = 15  # objects settle after set_init_state: keep re-measuring their geometry
MAX_REGRASPS = 3


@dataclass
class Geometry:
    """An object's world-frame collision extents: centre, narrowest horizontal axis, z range."""

    center: np.ndarray  # (3,) centre of the collision boxes' bounding box
    narrow_axis: np.ndarray  # (2,) unit horizontal direction of the smallest width
    narrow_width: float
    z_min: float
    z_max: float


def _rotation_z(theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def axis_angle_error(current: np.ndarray, target: np.ndarray) -> np.ndarray:
    """World-frame axis-angle vector of ``target @ current.T`` (the rotation still to go)."""
    r = target @ current.T
    cos = np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0)
    angle = math.acos(cos)
    if angle < 1e-6:
        return np.zeros(3)
    axis = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    norm = np.linalg.norm(axis)
    if norm < 1e-9:  # angle ~ pi: take the axis from the symmetric part
        w, v = np.linalg.eigh((r + r.T) / 2.0)
        axis = v[:, int(np.argmax(w))]
        norm = 1.0
    return axis / norm * angle


def grasp_rotation(narrow_axis: np.ndarray) -> np.ndarray:
    """The downward grip rotation whose closing direction (world y at yaw 0) lies along ``narrow_axis``.

    The gripper is symmetric under a half turn, so the yaw is folded into [-pi/2, pi/2].
    """
    theta = math.atan2(-narrow_axis[0], narrow_axis[1])
    theta = (theta + math.pi / 2) % math.pi - math.pi / 2
    return _rotation_z(theta) @ DOWN


def measure(sim, name: str) -> Geometry:
    """Collision-geometry extents of object ``name`` (all geoms of bodies named ``name...``)."""
    m, d = sim.model, sim.data
    bodies = {i for i in range(m.nbody) if m.body_id2name(i).startswith(name)}
    points = []
    for g in range(m.ngeom):
        if m.geom_bodyid[g] not in bodies or (m.geom_contype[g] == 0 and m.geom_conaffinity[g] == 0):
            continue
        aabb = m._model.geom_aabb[g]  # centre (3) and half sizes (3) in the geom frame
        c, h = aabb[:3], aabb[3:]
        corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * h + c
        points.append(d.geom_xpos[g] + corners @ d.geom_xmat[g].reshape(3, 3).T)
    if not points:
        raise ValueError(f"object {name!r} has no collision geometry")
    pts = np.concatenate(points)
    body = m.body_name2id(f"{name}_main") if f"{name}_main" in [m.body_id2name(i) for i in bodies] else min(bodies)
    rot = d.body_xmat[body].reshape(3, 3)
    best = None
    for col in range(3):  # the body's axes that are (mostly) horizontal
        ax = rot[:2, col]
        if np.linalg.norm(ax) < 0.7:
            continue
        ax = ax / np.linalg.norm(ax)
        proj = pts[:, :2] @ ax
        width = float(proj.max() - proj.min())
        if best is None or width < best[1]:
            best = (ax, width)
    if best is None:  # lying on its side in an odd way: fall back to world y
        best = (np.array([0.0, 1.0]), float(np.ptp(pts[:, 1])))
    lo, hi = pts.min(0), pts.max(0)
    return Geometry(center=(lo + hi) / 2, narrow_axis=best[0], narrow_width=best[1], z_min=float(lo[2]),
                    z_max=float(hi[2]))


def holding(env, name: str) -> bool:
    """Whether both gripper fingers touch object ``name`` (robosuite's grasp check; ``env`` may be
    LIBERO's wrapper, whose ``env`` is the robosuite environment)."""
    inner = getattr(env, "env", env)
    return bool(inner._check_grasp(gripper=inner.robots[0].gripper, object_geoms=inner.objects_dict[name]))


@dataclass
class PickPlaceExpert:
    """The state machine; ``act(env)`` returns the clean 7-d action for the current state.

    ``phase`` names where it is; ``regrasps`` counts recoveries. Call ``reset()`` per episode.
    """

    target: str
    container: str
    phase: str = "approach"
    regrasps: int = 0
    t: int = 0
    _phase_t: int = 0
    _geo: Geometry | None = field(default=None, repr=False)
    _box: Geometry | None = field(default=None, repr=False)
    _grasp_z: float = 0.0
    _grasp_obj_z: float = 0.0
    _rot: np.ndarray = field(default_factory=lambda: DOWN.copy(), repr=False)

    @classmethod
    def for_env(cls, env) -> PickPlaceExpert:
        objs = list(env.obj_of_interest)
        if len(objs) < 2:
            raise ValueError(f"a pick-and-place task names an object and a container; this one names {objs}")
        return cls(target=objs[0], container=objs[1])

    def reset(self) -> None:
        self.phase, self.regrasps, self.t, self._phase_t = "approach", 0, 0, 0
        self._geo = self._box = None

    def take_over(self, env, rest_z: float) -> None:
        """Continue from a state another controller (a policy) reached: the relabelling of DAgger.

        The phase is read from the state alone: holding the target (both fingers touch it)
        resumes at ``lift``, with the hand-to-bottom offset measured now and ``rest_z`` (the
        target's bottom before anything moved it) as the drop reference; anything else starts
        at ``approach``, which opens the gripper on the way up (a missed grasp is a regrasp).
        """
        self.reset()
        sim = env.sim
        self.t = MEASURE_STEPS  # the objects settled long ago: measure once, not for 15 steps
        self._geo, self._box = measure(sim, self.target), measure(sim, self.container)
        self._rot = grasp_rotation(self._geo.narrow_axis)
        if holding(env, self.target):
            here = sim.data.get_site_xpos(GRIP_SITE)
            self._grasp_obj_z = float(rest_z)
            self._grasp_z = float(rest_z + here[2] - self._geo.z_min)
            self._goto("lift")

    # ---- helpers -----------------------------------------------------------------------------
    def _goto(self, phase: str) -> None:
        self.phase, self._phase_t = phase, 0

    @staticmethod
    def _servo(sim, pos: np.ndarray, rot: np.ndarray, gripper: float) -> np.ndarray:
        here = sim.data.get_site_xpos(GRIP_SITE)
        cur = sim.data.get_site_xmat(GRIP_SITE)
        a = np.zeros(7)
        a[:3] = np.clip(POS_GAIN * (pos - here), -1.0, 1.0)
        a[3:6] = np.clip(axis_angle_error(cur, rot) / ROT_LIMIT, -1.0, 1.0)
        a[6] = gripper
        return a

    def _grasp_point(self) -> np.ndarray:
        g = self._geo
        height = g.z_max - g.z_min
        z = max(g.z_min + 0.012, g.z_max - 0.03) if height > 0.045 else g.z_min + min(0.012, height / 2)
        return np.array([g.center[0], g.center[1], z])

    # ---- the machine -------------------------------------------------------------------------
    def act(self, env) -> np.ndarray:
        sim = env.sim
        self.t += 1
        self._phase_t += 1
        if self._geo is None or (self.phase in ("approach", "descend") and self.t <= MEASURE_STEPS) \
                or self.phase == "approach":
            self._geo = measure(sim, self.target)
            self._rot = grasp_rotation(self._geo.narrow_axis)
        if self._box is None or self.t <= MEASURE_STEPS:
            self._box = measure(sim, self.container)
        here = sim.data.get_site_xpos(GRIP_SITE)
        grasp = self._grasp_point()
        if self.phase == "approach":
            goal = grasp + np.array([0.0, 0.0, HOVER])
            rot_err = np.linalg.norm(axis_angle_error(sim.data.get_site_xmat(GRIP_SITE), self._rot))
            if np.linalg.norm((goal - here)[:2]) < 0.01 and abs(goal[2] - here[2]) < 0.03 and rot_err < 0.1:
                self._goto("descend")
            return self._servo(sim, goal, self._rot, -1.0)
        if self.phase == "descend":
            self._geo = measure(sim, self.target)  # track the object while coming down
            grasp = self._grasp_point()
            err = grasp - here
            if (np.linalg.norm(err[:2]) < XY_TOL and abs(err[2]) < 0.008) or self._phase_t > 60:
                self._grasp_z, self._grasp_obj_z = float(grasp[2]), self._geo.z_min
                self._goto("close")
            return self._servo(sim, grasp, self._rot, -1.0)
        if self.phase == "close":
            goal = np.array([grasp[0], grasp[1], self._grasp_z]) if self._phase_t < 3 else here.copy()
            if self._phase_t >= CLOSE_STEPS:
                self._goto("lift")
            return self._servo(sim, goal, self._rot, 1.0)
        if self.phase == "lift":
            goal = np.array([here[0], here[1], self._lift_z()])
            geo = measure(sim, self.target)
            if here[2] - self._grasp_z > 0.05:
                if geo.z_min - self._grasp_obj_z < 0.025:  # the hand rose, the object did not: regrasp
                    return self._regrasp(sim)
                self._goto("carry")
            return self._servo(sim, goal, self._rot, 1.0)
        if self.phase == "carry":
            box = self._box
            goal = np.array([box.center[0], box.center[1], self._lift_z()])
            if measure(sim, self.target).z_min - self._grasp_obj_z < 0.02:  # dropped on the way
                return self._regrasp(sim)
            if np.linalg.norm((goal - here)[:2]) < 0.012:
                self._goto("lower")
            return self._servo(sim, goal, self._rot, 1.0)
        if self.phase == "lower":
            box = self._box
            # the object's bottom ~3 cm above the container's rim
            hand_to_bottom = self._grasp_z - self._grasp_obj_z
            goal = np.array([box.center[0], box.center[1], box.z_max + 0.03 + hand_to_bottom])
            if abs(goal[2] - here[2]) < 0.015 or self._phase_t > 40:
                self._goto("release")
            return self._servo(sim, goal, self._rot, 1.0)
        if self.phase == "release":
            if self._phase_t >= RELEASE_STEPS:
                self._goto("retreat")
            return self._servo(sim, here.copy(), self._rot, -1.0)
        # retreat: up and away, open (success usually fires during release)
        goal = np.array([here[0], here[1], self._lift_z()])
        return self._servo(sim, goal, self._rot, -1.0)

    def _lift_z(self) -> float:
        return max(self._grasp_z + LIFT, self._box.z_max + 0.12 + (self._grasp_z - self._grasp_obj_z))

    def _regrasp(self, sim) -> np.ndarray:
        self.regrasps += 1
        self._goto("approach" if self.regrasps <= MAX_REGRASPS else "retreat")
        here = sim.data.get_site_xpos(GRIP_SITE)
        return self._servo(sim, here + np.array([0.0, 0.0, 0.02]), self._rot, -1.0)


__all__ = ["DOWN", "Geometry", "PickPlaceExpert", "axis_angle_error", "grasp_rotation", "holding", "measure"]
