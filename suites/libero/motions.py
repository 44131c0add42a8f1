"""Motion primitives of the scripted LIBERO expert, shared by its plans.

A ``Skill`` achieves one BDDL predicate through the 7-d OSC delta interface, as a small closed-loop state
machine (``phase``, a member of the skill's ``Phase`` enum) over privileged state: ``PickPlace`` (On / In:
align, descend, grasp, lift, carry, lower, release; its grasp in progress is a ``Grasp``, a sideways entry a
``SideEntry``), ``PullHandle`` (Open a drawer: grasp its handle with the hand level, pull along the slide),
``PushHandle`` (Close a drawer: push its handle home), ``TurnKnob`` (Turnon / Turnoff a stove: pinch the
knob's bar and turn the wrist), ``PushObject`` (On a table region the object can slide to, e.g. "push the
plate"), ``PushDoor`` / ``PullDoor`` (Close / Open a hinged door: a microwave's), ``LayIn`` (In a roofed
region lower than the object stands: push it over, slide it in), ``Nudge`` / ``Drag`` (move an object a few
cm out of the way, from outside / from inside it). ``step`` returns the next action, or None once the skill has
finished (its predicate holds and the hand is clear, or it gave up). Every skill keeps its state on itself;
the expert builds new ones per episode.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

POS_SCALE, ROT_SCALE = 0.05, 0.5  # OSC_POSE: metres / radians per action unit
OPEN, CLOSE, HOLD = -1.0, 1.0, 0.0  # HOLD: the finger command stays where it is
PRECLOSE_STEPS = 5  # finger command -1 -> +0.25: fingertips settle about 5 cm apart
MAX_OPENING = 0.075  # usable finger opening of the Panda gripper (m)
CLOSED_ON_NOTHING = 0.003  # finger joint gap (m) below which the hand holds nothing
MAX_ATTEMPTS = 4
FINGER_REACH = 0.048  # fingertip distance from the hand centre when open
DOWN = np.array([0.0, 0.0, -1.0])
UP = np.array([0.0, 0.0, 1.0])
TILT = 0.8  # PushHandle: horizontal lean of the fingers per unit down
ELBOW_LIMIT = -0.0698  # Panda joint 4's upper limit: the elbow straight
FAR_REACH = 0.70  # an object farther than this (m, horizontally) from the robot's base is at the edge of reach
WRIST_LIMIT = 2.8973  # Panda joint 7's range is +-this
LOW_HANDLE = 0.09  # a drawer handle lower than this (m) above its cabinet's base: the level hand does not fit
HOOK_PITCH = np.radians(60.0)  # PullHandle on a low handle: the fingers point this far below level
PALM_TOP = 0.125  # the top of the palm above the eef (m)
NUDGE_TILT = np.radians(45.0)  # Nudge next to an open drawer: fingers tipped back this far from vertical
LAY_TILT = np.radians(60.0)  # LayIn's slide: the fingers tipped forward this far from vertical
ELBOW_MARGIN = 0.35  # joint 4 this close (rad) to its limit: the OSC can stall (see ``move``)


# -- geometry and control helpers -----------------------------------------------------------------
def hand_rotation(finger_axis: np.ndarray, pointing: np.ndarray = DOWN) -> np.ndarray:
    """Hand frame whose fingers point along ``pointing`` and close along ``finger_axis`` (made orthogonal)."""
    z = np.asarray(pointing, dtype=np.float64)
    z = z / np.linalg.norm(z)
    y = np.asarray(finger_axis, dtype=np.float64)
    if np.allclose(z, DOWN):
        y = np.array([y[0], y[1], 0.0])
    y = y - (y @ z) * z
    y /= np.linalg.norm(y)
    return np.column_stack([np.cross(y, z), y, z])


def flat(v: np.ndarray) -> np.ndarray:
    v = np.array([v[0], v[1], 0.0], dtype=np.float64)
    return v / (np.linalg.norm(v) + 1e-9)


def move(ctx, target, axis, grip, max_speed: float = 1.0, pointing=DOWN, gain: float | None = None,
         free_tilt: bool = False, loose: bool = False) -> np.ndarray:
    """P-control of the hand towards ``target`` (m, world) and the hand frame ``hand_rotation(axis, pointing)``.
    ``free_tilt``: while the elbow is near straight, correct only the hand's yaw. There the OSC's orientation
    torque cancels the position torque (a far reach, e.g. carrying to a plate at the arm's edge) and the hand
    stalls; letting the hand pitch a little lets it move and the elbow bend again. ``loose``: the same, whatever
    the elbow (a stall seen by the caller)."""
    k = ctx.gain if gain is None else gain
    dpos = np.clip(k * (np.asarray(target) - ctx.eef) / POS_SCALE, -max_speed, max_speed)
    err = Rotation.from_matrix(hand_rotation(axis, pointing) @ ctx.rot.T).as_rotvec()
    if loose or (free_tilt and ctx.q is not None and ELBOW_LIMIT - float(ctx.q[3]) < ELBOW_MARGIN):
        err[:2] = 0.0
    drot = np.clip(k * err / ROT_SCALE, -1.0, 1.0)
    return np.concatenate([dpos, drot, [grip]])


def same_way(axis: np.ndarray, rot: np.ndarray, q: np.ndarray | None = None) -> np.ndarray:
    """The finger axis is symmetric: of +-axis, the one nearer the hand's current one (the shorter turn), unless
    that turn would take joint 7 (the wrist, about the hand's axis) past its range; then the other way round."""
    axis = -axis if axis @ rot[:, 1] < 0 else axis
    if q is not None and abs(rot[2, 2] + 1.0) < 0.3:  # hand about pointing down: a yaw by d turns joint 7 by -d
        d = float(np.arctan2(np.cross(rot[:, 1], axis)[2], rot[:, 1] @ axis))
        if abs(float(q[6]) - d) > WRIST_LIMIT - 0.25:
            axis = -axis
    return axis


def level_finger_axis(ctx, pointing: np.ndarray) -> np.ndarray:
    """For a level hand (fingers along ``pointing``, closing vertically): UP or DOWN, whichever turns joint 7
    (the wrist, about the hand's own axis) less far towards its stops. The turn about the hand's axis is
    estimated from the rotation vector of the whole re-orientation (KITCHEN_SCENE4: after shutting the bottom
    drawer, turning level with UP ran the wrist into -2.90 rad and the hand stopped 15 cm above the handle)."""
    if ctx.q is None:
        return UP

    # UP unless it would take the wrist near its stop and DOWN would not
    return DOWN if wrist_after(ctx, UP, pointing) > WRIST_LIMIT - 0.25 > wrist_after(ctx, DOWN, pointing) else UP


def wrist_after(ctx, axis: np.ndarray, pointing: np.ndarray) -> float:
    """|joint 7| after turning the hand to ``hand_rotation(axis, pointing)``, estimated from the rotation
    vector's part along the hand's own axis (joint 7 turns the hand about it)."""
    rv = Rotation.from_matrix(hand_rotation(axis, pointing) @ ctx.rot.T).as_rotvec()
    return abs(float(ctx.q[6]) + float(rv @ ctx.rot[:, 2]))


def table_height(p) -> float:
    """The table top: the lowest bottom of the movable objects (they all start on the table)."""
    return min(float(b["aabb"][0][2]) for b in p["objects"].values() if not b["is_fixture"])


def yaw_error(rot: np.ndarray, axis: np.ndarray) -> float:
    return abs(float(np.arctan2(np.cross(rot[:, 1], axis)[2], rot[:, 1] @ axis)))


def joint_state_holds(art: dict[str, Any], kind: str) -> bool:
    """LIBERO's is_open / is_close / turn_on / turn_off of a joint, from the owner's ranges."""
    q = art["qpos"]
    if kind in ("open", "close"):
        r_open = art["open_ranges"] or [0.1, 0.2]
        negative = np.mean(r_open) < 0  # the opening direction of qpos
        if kind == "open":
            return q < max(r_open) if negative else q > min(r_open)
        r = art["close_ranges"] or [0.0, 0.0]
        return q > min(r) if negative else q < max(r)
    if kind == "turnon":
        return q >= min(art["turnon_ranges"] or [0.5])
    return q < max(art["turnoff_ranges"] or [0.0])


class Ctx:
    """What a skill sees each step."""

    def __init__(self, p, eef, rot, finger_gap, gain, q=None):
        self.p, self.eef, self.rot, self.finger_gap, self.gain = p, eef, rot, finger_gap, gain
        self.q = None if q is None else np.asarray(q, dtype=np.float64)  # arm joint angles


# -- skills: typed phases ---------------------------------------------------------------------------
# Each skill's phases are a ``StrEnum`` (its ``Phase``), every one with START and DONE; the values are the
# names ``LiberoExpertPolicy.phase`` and ``benchmarks/libero_expert.py --trace`` show.
class SkillPhase(StrEnum):
    START = "start"
    DONE = "done"


class Skill:
    """A closed-loop state machine: ``phase`` (a member of the class's ``Phase``), ``t_phase`` (steps in it)."""

    name = "skill"
    Phase: type[StrEnum] = SkillPhase

    def __init__(self, goal_index: int | None):
        self.goal_index = goal_index
        self.phase: StrEnum = self.Phase.START
        self.t_phase = 0
        self.attempts = 0
        self.hold_steps = 0  # consecutive steps the predicate has held (a push stops after a few)

    def _set(self, phase: StrEnum) -> None:
        assert phase in self.Phase, (type(self).__name__, phase)
        self.phase, self.t_phase = phase, 0

    def restart(self) -> None:
        """Run again from the start (the expert, when the predicate came undone)."""
        self._set(self.Phase.START)

    def _begin(self, p, first: StrEnum) -> bool:
        """At START: finish at once (True) if the predicate holds already, else go on to ``first``."""
        if self.phase is self.Phase.START:
            if self.holds(p):
                self._set(self.Phase.DONE)
                return True
            self._set(first)
        return False

    def holds(self, p) -> bool:
        return bool(p["goal_holds"][self.goal_index]) if self.goal_index is not None else self._holds(p)

    def _holds(self, p) -> bool:
        raise NotImplementedError

    def step(self, ctx: Ctx) -> np.ndarray | None:
        self.t_phase += 1
        if self.phase is self.Phase.DONE:
            return None
        return self._step(ctx)

    def _step(self, ctx: Ctx) -> np.ndarray | None:
        raise NotImplementedError

    def _retreat(self, ctx, grip=OPEN, steps: int = 12, direction=UP) -> np.ndarray | None:
        """Back off along ``direction``; finish, or start again if the predicate does not hold."""
        if self.t_phase > steps:
            if self.holds(ctx.p):
                self._set(self.Phase.DONE)
                return None
            self.attempts += 1
            self._set(self.Phase.START if self.attempts < MAX_ATTEMPTS else self.Phase.DONE)
        return move(ctx, ctx.eef + 0.1 * np.asarray(direction), ctx.rot[:, 1], grip, pointing=ctx.rot[:, 2])


class JointSkill(Skill):
    """A skill on one articulated joint (a drawer's slide, a door's or a knob's hinge); its predicate is
    LIBERO's ``kind`` check of the joint (``joint_state_holds``)."""

    kind = "open"

    def __init__(self, goal_index: int | None, joint: str):
        super().__init__(goal_index)
        self.joint = joint

    def _holds(self, p):
        return joint_state_holds(p["articulations"][self.joint], self.kind)


def joint_of_region(p, region: str) -> str | None:
    """The articulated joint a region site (a drawer's inside) moves with, or the fixture's single joint."""
    site = p["sites"].get(region)
    if site and site.get("joints"):
        return site["joints"][0]
    owner = region if region in p["objects"] else None
    if owner:
        js = [j for j, a in p["articulations"].items() if a["owner"] == owner]
        return js[0] if js else None
    return None


# -- pick and place -------------------------------------------------------------------------------
def _within(bottom: np.ndarray, centre: np.ndarray, f: dict) -> bool:
    """An object (bottom corner, centre) sits inside a fixture (a drawer), not on the table beside it (an open
    drawer's box reaches over the table)."""
    lo, hi = f["aabb"]
    return bool(f["is_fixture"] and np.all(centre > lo) and np.all(centre < hi) and bottom[2] > lo[2] + 0.005)


def _hand_hits_open_drawer(p, point: np.ndarray, axis: np.ndarray) -> bool:
    """Would the hand (pointing down, fingers along ``axis``, about 21 x 7 cm) at ``point`` overlap an open
    drawer standing higher than the hand's underside?"""
    a = flat(axis)
    b = np.array([-a[1], a[0], 0.0])
    pts = [point[:2] + s * 0.105 * a[:2] + t * 0.035 * b[:2] for s in np.linspace(-1, 1, 7) for t in (-1, 0, 1)]
    for art in p["articulations"].values():
        if art["type"] != "slide" or abs(art["qpos"]) < 0.02 or "box" not in art:
            continue
        lo, hi = art["box"]
        if hi[2] > point[2] + 0.02 and any(np.all(q > lo[:2] - 0.005) and np.all(q < hi[:2] + 0.005) for q in pts):
            return True
    return False


def hand_clear_height(p, start: np.ndarray, goal: np.ndarray, axis: np.ndarray, exclude: str | None = None) -> float:
    """Lowest eef height at which the hand (21 x 7 cm, its underside 2.2 cm above the eef) passes over every
    fixture under its footprint along the straight path from ``start`` to ``goal`` (xy)."""
    a = flat(axis)
    b = np.array([-a[1], a[0], 0.0])
    offsets = [s * 0.105 * a[:2] + t * 0.035 * b[:2] for s in np.linspace(-1, 1, 7) for t in (-1, 0, 1)]
    z = -np.inf
    for name, f in p["objects"].items():
        if not f["is_fixture"] or name == exclude:
            continue
        lo, hi = f["aabb"]
        for t in np.linspace(0.0, 1.0, 9):
            q0 = start[:2] + t * (goal[:2] - start[:2])
            if any(np.all(q0 + o > lo[:2]) and np.all(q0 + o < hi[:2]) for o in offsets):
                z = max(z, float(hi[2]) - 0.022 + 0.015)
                break
    return z


def travel_height(p, start: np.ndarray, goal: np.ndarray) -> float:
    """Height to keep while moving between two points: above any open drawer the straight path passes."""
    z = -np.inf
    for a in p["articulations"].values():
        if a["type"] != "slide" or abs(a["qpos"]) < 0.02 or "box" not in a:
            continue
        lo, hi = a["box"][0][:2] - 0.06, a["box"][1][:2] + 0.06
        for t in np.linspace(0.0, 1.0, 11):
            q = start[:2] + t * (goal[:2] - start[:2])
            if np.all(q > lo) and np.all(q < hi):
                z = max(z, float(a["box"][1][2]) + 0.06)
                break
    return z


@dataclass(slots=True)
class Grasp:
    """PickPlace's grasp in progress (one try): planned in ALIGN, filled in as the later phases run; a new one
    for every try."""

    point: np.ndarray | None = None  # eef target of the grasp
    axis: np.ndarray | None = None  # finger axis
    planned_at: np.ndarray | None = None  # the object's position and up axis when planned (None: not planned)
    age: int = 0  # steps since the plan: a dropped object is still falling for a few
    above: np.ndarray | None = None  # the hand's point above the grasp
    flipped: bool = False  # the finger axis turned round once at the wrist's stop
    preclose: int = 0  # steps of closing the fingers part way before the descent (0: none)
    pivots: bool = False  # held so it tips about the fingers (a pan by its handle, a mug by its rim): more drift
    swings: bool = False  # a tall object held by its rim: lifted higher, carried slower
    z_hist: list[float] = field(default_factory=list)  # eef heights in DESCEND (stall check)
    offset: np.ndarray | None = None  # hand-to-object offset at the close, kept while carrying
    grip_height: float | None = None  # the eef above the object's bottom at the close, as it stood
    lift_z: float | None = None  # height to carry at
    lift_xy: np.ndarray | None = None  # where the lift went straight up from
    entry: SideEntry | None = None  # slid in sideways (``SideEntry.plan``), once ``entry_known``
    entry_known: bool = False
    slot: tuple[np.ndarray, float] | None = None  # a narrow compartment (``_slot``), once ``slot_known``
    slot_known: bool = False
    lower_hist: list[float] = field(default_factory=list)  # eef heights in LOWER (stall check)
    toppled: bool = False  # pushed over in the drawer once already


class PickPhase(StrEnum):
    START = "start"
    ALIGN = "align"  # above the grasp point, the fingers turned to the grasp axis
    PRECLOSE = "preclose"  # narrow the fingers before coming down
    DESCEND = "descend"
    CLOSE = "close"
    LIFT = "lift"
    CARRY = "carry"  # over the destination
    LOWER = "lower"
    RELEASE = "release"
    RETREAT = "retreat"  # up and away; a bad drop tries again
    STAGE = "stage"  # side entry (``SideEntry``): short of the opening, still pointing down
    LEVEL = "level"  # turned to point into the region, down to its floor
    INSERT = "insert"  # along the entry direction
    BACK = "back"  # out again, the fingers open
    TOPPLE_ABOVE = "topple-above"  # push a tall object standing in a drawer over (``_topple_step``)
    TOPPLE_DOWN = "topple-down"
    TOPPLE_PUSH = "topple-push"
    DONE = "done"


HELD_PHASES = (PickPhase.LIFT, PickPhase.CARRY, PickPhase.LOWER, PickPhase.STAGE, PickPhase.LEVEL, PickPhase.INSERT)
ENTRY_PHASES = (PickPhase.STAGE, PickPhase.LEVEL, PickPhase.INSERT, PickPhase.BACK)
TOPPLE_PHASES = (PickPhase.TOPPLE_ABOVE, PickPhase.TOPPLE_DOWN, PickPhase.TOPPLE_PUSH)


# grasp planning: where and how to take the object
def make_room(p, obj: str, rot, q, attempts: int, preclose: bool) -> tuple["Nudge | None", bool]:
    """If the hand, coming down for a grasp across a box, would land on a taller neighbour (a basket's
    rim), first slide the object away from it along the finger axis (a ``Nudge``). Also: whether to take a
    tall thin object near its top instead (the second value)."""
    o = p["objects"][obj]
    ext = o["local_aabb"][1] - o["local_aabb"][0]
    if min(ext[0], ext[1]) > MAX_OPENING:
        return _away_from_drawer(p, obj), False
    point, axis = grasp_pose(p, obj, rot, q, attempts, preclose, False, Grasp())
    a = flat(axis)
    c = (o["aabb"][0] + o["aabb"][1]) / 2
    inside = any(_within(o["aabb"][0], c, f) for f in p["objects"].values())
    if not inside and _hand_hits_open_drawer(p, point, axis):
        # the hand across the box would come down on an open drawer beside it: slide the box away from
        # the drawer along the finger axis, just far enough
        for shift in (0.02, 0.03, 0.04, 0.05, 0.06, 0.08):
            for sign in (1.0, -1.0):
                if not _hand_hits_open_drawer(p, point + sign * shift * a, axis):
                    # 2 cm to spare: the grasp's palm then passes the drawer's handle
                    return Nudge(obj, c[:2] + sign * (shift + 0.03) * a[:2]), False
    b = np.array([-a[1], a[0], 0.0])
    need = 0.0
    for name, other in p["objects"].items():
        lo, hi = other["aabb"]
        if name == obj or other["is_fixture"] or hi[2] < point[2] + 0.022:
            continue
        corners = np.array([[x, y] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])]) - point[:2]
        along, across = corners @ a[:2], corners @ b[:2]
        if across.max() < -0.035 or across.min() > 0.035 or along.max() < -0.105 or along.min() > 0.105:
            continue
        if along.min() > 0:  # on the + side of the hand: move the object towards -a
            need = min(need, along.min() - 0.115) if need <= 0 else need
        elif along.max() < 0:
            need = max(need, along.max() + 0.115) if need >= 0 else need
    if need == 0.0 or abs(need) > 0.08:
        return None, False
    if ext[2] > 3.0 * min(ext[0], ext[1]):
        # tall and thin (a book standing up): pushed across its thin side it falls over. Take it higher
        # instead, near its top: there only the open fingers come down beside it, the hand stays above
        return None, True
    return Nudge(obj, c[:2] + a[:2] * need), False


def _away_from_drawer(p, obj: str) -> "Nudge | None":
    """A wide object (a bowl, pinched at its rim) standing right in front of an open drawer, not under it: for
    every rim grasp the forearm comes down on the drawer (KITCHEN_SCENE5: the bowl's rim 1.2 cm from the
    open top drawer's handle; the gap behind it is under the handle, no place for a hand). Drag it 6 cm
    straight out along the slide first, the fingertips inside it pressing its far rim (``Drag``)."""
    o = p["objects"][obj]
    olo, ohi = o["aabb"]
    for art in p["articulations"].values():
        if art["type"] != "slide" or abs(art["qpos"]) < 0.02 or "box" not in art or "open_dir" not in art:
            continue
        lo, hi = art["box"]
        if lo[2] > ohi[2] + PALM_TOP or np.all(olo[:2] < hi[:2]) and np.all(ohi[:2] > lo[:2]):
            continue  # far above it, or the object stands (half) under it: the plan shuts or works round it
        u = flat(art["open_dir"])
        k = int(np.argmax(np.abs(u[:2])))  # along the slide; 1 - k across it
        across = min(ohi[1 - k], hi[1 - k]) - max(olo[1 - k], lo[1 - k])
        gap = max(olo[k] - hi[k], lo[k] - ohi[k])
        if across > 0.03 and gap < 0.03:  # in front of the drawer's face, not beside it (libero_goal 3)
            c = (olo + ohi) / 2
            return Drag(obj, c[:2] + u[:2] * 0.06)
    return None


def _box(o: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """An object's world box (lo, hi), its own-frame extent, its rotation matrix and its box centre."""
    lo, hi = o["aabb"]
    llo, lhi = o["local_aabb"]
    return lo, hi, lhi - llo, Rotation.from_quat(o["quat"]).as_matrix(), (lo + hi) / 2


def grasp_pose(p, obj: str, rot: np.ndarray, q, attempts: int, preclose: bool, high_grasp: bool,
               g: Grasp) -> tuple[np.ndarray, np.ndarray]:
    """Grasp point (eef target) and finger axis for the object to pick; sets ``g``'s pivots / swings /
    preclose."""
    o = p["objects"][obj]
    lo, hi, extent, body, centre = _box(o)
    height = hi[2] - lo[2]
    if "handle" in o:  # a long handle (a frying pan): pinch it across, at its middle
        h = o["handle"]
        out = flat(h["pos"] - np.asarray(o["pos"]))
        axis = np.cross(UP, out)
        point = np.array([h["pos"][0], h["pos"][1], h["box"][1][2] - 0.012]) - out * 0.05  # nearer the pan
        g.pivots = True  # held by the handle, the pan tips about the fingers: not a lost grasp
        if _crowded(p, obj, point, axis, float(point[2])):
            g.preclose = PRECLOSE_STEPS  # a neighbour beside the handle: narrower fingers
    elif min(extent[0], extent[1]) > MAX_OPENING and (extent[2] < 1.4 * min(extent[0], extent[1])
                                                      or min(extent[0], extent[1]) > MAX_OPENING + 0.012):
        point, axis = _rim_grasp(p, obj, rot[:, 1], attempts)
        if extent[2] >= 1.4 * min(extent[0], extent[1]):  # a tall mug held by its rim swings as it goes
            g.pivots = g.swings = True
        if preclose:  # narrow the fingers so the inner one clears the bowl's floor
            g.preclose = PRECLOSE_STEPS
    else:  # close across the narrower horizontal side of the object's own box
        short = 0 if extent[0] <= extent[1] else 1
        axis = body[:, short]
        point = centre.copy()
        point[2] = max(lo[2] + 0.5 * height, hi[2] - 0.03) if height > 0.05 else lo[2] + 0.6 * height
        if high_grasp:
            point[2] = hi[2] - 0.018
        width = float(extent[short])
        if extent[1 - short] < MAX_OPENING - 0.01 and _hand_hits_open_drawer(p, point, axis) \
                and not _hand_hits_open_drawer(p, point, body[:, 1 - short]):
            axis, width = body[:, 1 - short], float(extent[1 - short])  # the hand along an open drawer's front
        if width < 0.05 and _crowded(p, obj, centre, axis, float(point[2])):
            g.preclose = PRECLOSE_STEPS - 1  # open fingertips would hit a neighbour: narrow them
    axis = np.array([axis[0], axis[1], 0.0])
    axis /= np.linalg.norm(axis) + 1e-9
    return point, same_way(axis, rot, q)


def _rim_grasp(p, obj: str, current: np.ndarray, attempts: int) -> tuple[np.ndarray, np.ndarray]:
    """Wide and round (bowls, mugs): pinch the rim; a tall one (a moka pot) is taken across its body unless it
    is too wide for the open fingers (the tall red mug). Retries try the wall a quarter turn round, then the
    opposite sides (walls of a drawer, ...). (point, axis)."""
    o = p["objects"][obj]
    lo, hi, extent, body, centre = _box(o)
    llo, lhi = o["local_aabb"]
    inside = any(_within(lo, centre, f) for f in p["objects"].values())
    # in a drawer: its front and the cabinet block one axis
    order = [(0, 1), (1, 1), (0, -1), (1, -1)]
    first = (attempts + int(inside)) % 4
    radius = 0.5 * min(extent[0], extent[1]) - 0.012
    rim = np.array([(llo[0] + lhi[0]) / 2, (llo[1] + lhi[1]) / 2, lhi[2] - 0.015])
    choice = None
    tilted = body[2, 2] < 0.995
    base = current
    if tilted:  # fingers along the tilt's hinge: there the wall stands upright between them
        hinge = np.cross(UP, body[:, 2])
        base = flat(hinge) if hinge @ current >= 0 else -flat(hinge)
    base_xy = np.asarray(p["robot_base"])[:2]
    if np.linalg.norm(centre[:2] - base_xy) > FAR_REACH:
        # at the edge of the arm's reach: the rim points nearest the robot first (the far ones may be
        # out of reach with the hand upright), whatever else would have come first
        def reach(tf):
            ax = base if not tf[0] else np.array([-base[1], base[0], 0.0])
            return -abs(float(ax[:2] @ flat(centre - np.asarray(p["robot_base"]))[:2]))
        order = sorted(order, key=reach)
        order = [(t, 0) for t, _ in order[::2]]  # 0: the side nearer the robot (below)
        order = order + [(t, 2) for t, _ in order]  # 2: the side away from other objects
        first, inside = attempts % 4, False
    for n in range(4 if not inside else 1):  # skip grasps whose hand would hit an open drawer
        turn, flip = order[(first + n) % 4]
        axis = base if not turn else np.array([-base[1], base[0], 0.0])
        # in the bowl's own frame, so a tilted bowl (e.g. resting on a ramekin) is pinched at its wall
        u = body.T @ np.array([axis[0], axis[1], 0.0])
        u[2] = 0.0
        u /= np.linalg.norm(u) + 1e-9
        points = {s: np.asarray(o["pos"]) + body @ (rim + s * radius * u) for s in (1.0, -1.0)}
        if flip == 0:  # the side nearer the robot
            out = flat(centre - np.asarray(p["robot_base"]))
            side = -1.0 if (points[1.0] - points[-1.0])[:2] @ out[:2] > 0 else 1.0
        elif flip == 2:
            side = _clear_side(p, obj, centre, axis, radius)
        elif tilted and turn:  # across the tilt: take the raised side, where the inner finger has room
            side = flip * (1.0 if points[1.0][2] >= points[-1.0][2] else -1.0)
        else:
            side = flip * _clear_side(p, obj, centre, axis, radius)
        choice = choice or (axis, points[side])
        if flip == 0 and _tip_gap(p, obj, centre, axis, radius, side, z=points[side][2]) < 0.01 and n < 3:
            continue  # the outer fingertip would come down on (into) a neighbour: the next option
        if not _hand_hits_open_drawer(p, points[side], axis):
            choice = (axis, points[side])
            break
    axis, point = choice
    return point, axis


def _crowded(p, obj: str, centre, axis, z) -> bool:
    """Does something else stand where a fully open fingertip would come down, beside the object?"""
    a = flat(axis)
    for name, o in p["objects"].items():
        lo, hi = o["aabb"]
        if name == obj or hi[2] < z or _within(p["objects"][obj]["aabb"][0], centre, o):
            continue
        for s in (1.0, -1.0):
            tip = centre[:2] + s * FINGER_REACH * a[:2]
            if np.all(tip > lo[:2] - 0.012) and np.all(tip < hi[:2] + 0.012):
                return True
    return False


def _tip_gap(p, obj: str, centre, axis, radius, side, z: float = -np.inf) -> float:
    """Horizontal distance from the outer fingertip of a rim pinch on ``side`` to everything else (that
    stands higher than ``z`` less 1 cm, the fingertips' lowest point, when ``z`` is given)."""
    tip = centre + side * (radius + FINGER_REACH) * axis
    gap = np.inf
    for name, o in p["objects"].items():
        lo, hi = o["aabb"]
        if name == obj or _within(p["objects"][obj]["aabb"][0], centre, o) or hi[2] < z - 0.01:
            continue  # the object itself, or the fixture it sits in (a drawer), or lower than the fingertip
        gap = min(gap, float(np.linalg.norm(np.maximum(0, np.maximum(lo[:2] - tip[:2], tip[:2] - hi[:2])))))
    return gap


def _clear_side(p, obj: str, centre, axis, radius) -> float:
    """The side (+1/-1 along the finger axis) whose outer fingertip is farther from everything else."""
    best, best_gap = 1.0, -np.inf
    for side in (1.0, -1.0):
        gap = _tip_gap(p, obj, centre, axis, radius, side)
        if gap > best_gap + 1e-6:
            best, best_gap = side, gap
    return best


# where the object goes
def _destination(p, dest: str, relation: str) -> tuple[np.ndarray, float]:
    """(x, y, z) to put the object's centre over, and the height its bottom must clear."""
    if dest in p["objects"]:
        lo, hi = p["objects"][dest]["aabb"]
        return np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, hi[2]]), float(hi[2])
    site = p["sites"][dest]
    pos = site["pos"]
    parent = p["objects"].get(site["parent"]) if site.get("parent") else None
    if relation == "in" and parent is not None:
        if site.get("joints"):  # a drawer: drop onto its floor from just above its open part
            return pos, float(pos[2] - abs(site["xmat"] @ site["size"])[2] + 0.02)
        return pos, float(parent["aabb"][1][2])  # drop in from above the rim
    top = float(pos[2] + site["size"][2])
    return pos, top


def _slot(p, obj: str, dest: str, relation: str) -> tuple[np.ndarray, float] | None:
    """In(obj, a narrow compartment) (a caddy's front slot) for a thin object held across its thin side (a
    book): (the finger axis turned along the compartment's narrow side, so the object goes in edge first;
    the compartment's floor height), or None when the object would fit any way round."""
    site = p["sites"].get(dest)
    o = p["objects"][obj]
    if relation != "in" or site is None or site.get("joints") or not site.get("parent") or "handle" in o:
        return None
    ext = o["local_aabb"][1] - o["local_aabb"][0]
    half = np.abs(site["xmat"]) @ site["size"]  # the region's half extents, world axes
    k = int(np.argmin(half[:2]))
    if min(ext[0], ext[1]) > MAX_OPENING or 2 * half[k] >= max(ext[0], ext[1]) + 0.01 \
            or 2 * half[k] < min(ext[0], ext[1]) + 0.01:
        return None
    axis = np.zeros(3)
    axis[k] = 1.0
    return axis, float(site["pos"][2] - half[2])


def _drawer_top(p, dest: str, relation: str) -> float:
    """Top of the drawer the object goes into (its walls; the object's bottom must pass over them with
    room for a rim-held bowl that slips a little in the fingers), or -inf."""
    site = p["sites"].get(dest)
    art = p["articulations"].get(site["joints"][0]) if site and site.get("joints") and relation == "in" else None
    return float(art["box"][1][2]) if art and "box" in art else -np.inf


def _dest_fixture(p, dest: str) -> str | None:
    """The fixture the object goes onto or into (its height is in ``clear`` already)."""
    if dest in p["objects"]:
        return dest
    site = p["sites"].get(dest)
    return site.get("parent") if site else None


def topple_plan(p, obj: str, dest: str, relation: str) -> tuple[np.ndarray, float] | None:
    """In(a tall object, a drawer) where, standing, its origin would be above the region's top (LIBERO's In
    tests the origin; KITCHEN_SCENE5's ketchup, 14.6 cm tall, stands 1.6 cm too high in the top drawer):
    stand it near one end of the drawer's long side, then push its top over towards the other end so it
    lies in the drawer. (The push direction, how far back from the drawer's middle to stand it), or None."""
    site = p["sites"].get(dest)
    if relation != "in" or site is None or not site.get("joints"):
        return None
    o = p["objects"][obj]
    half = np.abs(site["xmat"]) @ site["size"]
    standing = float(o["pos"][2] - o["aabb"][0][2])  # origin above the bottom, as it stands now
    if site["pos"][2] - half[2] + standing < site["pos"][2] + half[2] - 0.005:
        return None
    k = int(np.argmax(half[:2]))
    t = np.zeros(3)
    t[k] = 1.0
    ohalf = 0.5 * float(o["aabb"][1][k] - o["aabb"][0][k])
    return t, max(float(half[k]) - ohalf - 0.03, 0.0)


class PickPlace(Skill):
    """``on(obj, dest)`` / ``in(obj, region)``: align above the grasp point, descend, close, lift, carry over
    the destination, lower, release, retreat; retries a failed grasp or a bad drop (``MAX_ATTEMPTS``). Into a
    roofed region open on one side, the object is slid in sideways (``SideEntry``); a tall object standing too
    high in a drawer is pushed over (``_topple_step``)."""

    name = "pick"
    Phase = PickPhase

    def __init__(self, goal_index, obj: str, dest: str, relation: str, preclose: bool = False,
                 offset: tuple[float, float] = (0.0, 0.0)):
        super().__init__(goal_index)
        self.obj, self.dest, self.relation, self.preclose = obj, dest, relation, preclose
        self.offset = np.array([offset[0], offset[1], 0.0])  # where in the destination (several objects share it)
        self.grasp = Grasp()
        self.topple: np.ndarray | None = None  # tip it over in the drawer, this way (``plan_topple``)
        self.made_room, self.high_grasp = False, False  # ``make_room`` ran; take a tall thin object near its top
        self.sub: Skill | None = None  # the nudge ``make_room`` chose, run before the grasp
        self.q: np.ndarray | None = None  # the arm's joints at the last step

    def plan_topple(self, p) -> None:
        """See ``topple_plan``: stand it back from the drawer's middle, to push it over towards the far end."""
        plan = topple_plan(p, self.obj, self.dest, self.relation)
        if plan is not None:
            t, back = plan
            self.topple = t
            self.offset = self.offset - t * back

    def _step(self, ctx):
        self.q = ctx.q
        if self.phase is PickPhase.START:
            self.grasp = Grasp()
            if not self.made_room:
                self.made_room = True
                self.sub, self.high_grasp = make_room(ctx.p, self.obj, ctx.rot, self.q, self.attempts, self.preclose)
            self._set(PickPhase.ALIGN)
        if self.sub is not None:
            action = self.sub.step(ctx)
            if action is not None:
                return action
            self.sub = None
            self._set(PickPhase.ALIGN)
        return self._pick_step(ctx.p, ctx.eef, ctx.rot, ctx)

    def _pick_step(self, p, eef, rot, ctx) -> np.ndarray | None:
        before = {PickPhase.ALIGN: self._align, PickPhase.PRECLOSE: self._preclose,
                  PickPhase.DESCEND: self._descend, PickPhase.CLOSE: self._close}.get(self.phase)
        if before is not None:
            return before(p, eef, rot, ctx)
        g, o = self.grasp, p["objects"][self.obj]
        dest, clear = _destination(p, self.dest, self.relation)
        dest = dest + self.offset
        if g.lift_z is None:
            hand_to_bottom = eef[2] - float(o["aabb"][0][2])
            g.lift_z = max(clear + 0.06 + hand_to_bottom, g.point[2] + 0.10,
                           hand_clear_height(p, eef, dest, g.axis, exclude=_dest_fixture(p, self.dest)),
                           _drawer_top(p, self.dest, self.relation) + 0.04 + hand_to_bottom)
            if g.swings:  # its bottom swings below where it hung at the lift: more room, slower carry
                g.lift_z += 0.05
        if not g.entry_known:
            g.entry, g.entry_known = SideEntry.plan(p, self.obj, self.dest, self.relation, eef), True
        if self.phase in HELD_PHASES and not self._holding(p, eef, ctx.finger_gap):
            if self.holds(p):  # slipped from the fingers but landed where it should: let go, back off, finish
                self._set(PickPhase.RELEASE)
                return np.array([0, 0, 0, 0, 0, 0, OPEN], dtype=np.float64)
            return self._retry(ctx)
        if self.phase is PickPhase.LIFT:
            target = np.array([eef[0], eef[1], g.lift_z]) if self.t_phase > 1 else g.point + [0, 0, 0.1]
            if g.lift_xy is None:
                g.lift_xy = eef[:2].copy()
            target[:2] = g.lift_xy
            if eef[2] > g.lift_z - 0.015 or self.t_phase > 50:
                self._set(PickPhase.CARRY if g.entry is None else PickPhase.STAGE)
            return move(ctx, target, g.axis, CLOSE, free_tilt=True)
        if g.entry is not None and self.phase in ENTRY_PHASES:
            return g.entry.step(self, p, eef, rot, ctx, g.lift_z)
        if self.phase in (PickPhase.CARRY, PickPhase.LOWER):
            return self._carry_step(p, eef, rot, ctx, dest, clear)
        if self.phase is PickPhase.RELEASE:
            if self.t_phase >= 10:
                self._set(PickPhase.RETREAT if g.entry is None else PickPhase.BACK)
            return np.array([0, 0, 0, 0, 0, 0, OPEN], dtype=np.float64)
        if self.phase in TOPPLE_PHASES:
            return self._topple_step(p, eef, ctx)
        return self._retreat_step(p, eef, rot, ctx)

    @staticmethod
    def _above(g: Grasp, eef: np.ndarray | None = None) -> np.ndarray:
        if g.above is None:
            above = g.point + np.array([0, 0, 0.08])
            above[2] = max(above[2], min(eef[2], g.point[2] + 0.2))
            g.above = above
        return g.above

    def _align(self, p, eef, rot, ctx) -> np.ndarray:
        o = p["objects"][self.obj]
        g = self.grasp
        pose = np.concatenate([np.asarray(o["pos"]), Rotation.from_quat(o["quat"]).as_matrix()[:, 2]])
        if g.planned_at is not None and np.max(np.abs(pose - g.planned_at)) > 0.01:
            g = self.grasp = Grasp()  # it moved (a bowl sliding off a ramekin)
        if g.planned_at is None:
            g.point, g.axis = grasp_pose(p, self.obj, rot, self.q, self.attempts, self.preclose, self.high_grasp, g)
            g.planned_at, g.age = pose, 0
        g.age += 1
        above = self._above(g, eef)
        err = np.linalg.norm((above - eef)[:2])
        if err > 0.03:  # on the way: stay above an open drawer in between
            above = above.copy()
            above[2] = max(above[2], travel_height(p, eef, above))
        if ctx.q is not None and abs(float(ctx.q[6])) > WRIST_LIMIT - 0.05 and yaw_error(rot, g.axis) > 0.08 \
                and not g.flipped:
            # the wrist is at its stop short of the yaw (the OSC turns the hand mostly with joint 7, more
            # than ``same_way`` reckons): the other way round (libero_10 0: stuck 80 steps at +2.90 rad)
            g.axis, g.flipped = -g.axis, True
        if (err < 0.01 and yaw_error(rot, g.axis) < 0.08 and g.age > 4) or self.t_phase > 80:
            self._set(PickPhase.PRECLOSE if g.preclose else PickPhase.DESCEND)
        return move(ctx, above, g.axis, OPEN)

    def _preclose(self, p, eef, rot, ctx) -> np.ndarray:
        g = self.grasp
        if self.t_phase >= g.preclose:
            self._set(PickPhase.DESCEND)
        return move(ctx, self._above(g), g.axis, CLOSE)

    def _descend(self, p, eef, rot, ctx) -> np.ndarray:
        g = self.grasp
        g.z_hist.append(eef[2])
        stalled = len(g.z_hist) > 8 and g.z_hist[-8] - eef[2] < 0.004
        if stalled and eef[2] - g.point[2] > 0.015:  # resting on something: try another grasp
            return self._retry(ctx)
        if np.linalg.norm(g.point - eef) < 0.008 or self.t_phase > 40 or stalled:
            self._set(PickPhase.CLOSE)
        return move(ctx, g.point, g.axis, HOLD if g.preclose else OPEN, max_speed=0.6, free_tilt=True)

    def _close(self, p, eef, rot, ctx) -> np.ndarray:
        g, o = self.grasp, p["objects"][self.obj]
        if self.t_phase >= 12:
            g.offset = eef - np.asarray(o["pos"])  # hand-to-object offset, kept while carrying
            g.grip_height = float(eef[2] - o["aabb"][0][2])  # above its bottom, as it stood
            self._set(PickPhase.LIFT)
        return move(ctx, g.point, g.axis, CLOSE, free_tilt=True)

    def _carry_step(self, p, eef, rot, ctx, dest, clear) -> np.ndarray:
        """CARRY over the destination (turned edge-first to a narrow slot on the way), LOWER onto it."""
        g, o = self.grasp, p["objects"][self.obj]
        offset = eef - np.asarray(o["pos"])  # follow the object as it sits in the hand now
        if not g.slot_known:
            g.slot, g.slot_known = _slot(p, self.obj, self.dest, self.relation), True
        carry_axis = g.axis
        if g.slot is not None:  # turn the object edge-first to the slot on the way, lower it to the floor
            carry_axis = same_way(g.slot[0], rot, ctx.q)
            clear = g.slot[1]
            offset = eef - (o["aabb"][0] + o["aabb"][1]) / 2  # its middle over the slot's (a book's origin is off it)
        over = np.array([dest[0] + offset[0], dest[1] + offset[1], g.lift_z])
        if self.phase is PickPhase.CARRY:
            # into a slot: turned, and centred within a few mm (the slot leaves 1-2 cm round a book)
            turned = g.slot is None or (yaw_error(rot, carry_axis) < 0.04 and np.linalg.norm((over - eef)[:2]) < 0.004)
            if (np.linalg.norm((over - eef)[:2]) < 0.01 and turned) or self.t_phase > 80:
                self._set(PickPhase.LOWER)
            return move(ctx, over, carry_axis, CLOSE, free_tilt=True, max_speed=0.6 if g.swings else 1.0)
        bottom = float(o["aabb"][0][2])
        release_z = eef[2] - (bottom - (clear + 0.02))
        target = np.array([over[0], over[1], min(release_z, g.lift_z)])
        g.lower_hist.append(eef[2])
        stalled = len(g.lower_hist) > 6 and g.lower_hist[-6] - eef[2] < 0.003
        if abs(bottom - (clear + 0.02)) < 0.008 or self.t_phase > 40 or stalled:
            self._set(PickPhase.RELEASE)
        return move(ctx, target, carry_axis, CLOSE, free_tilt=True, max_speed=0.5 if g.slot else 1.0)

    def _retreat_step(self, p, eef, rot, ctx) -> np.ndarray | None:
        """RETREAT: up and away; if the goal is not met the object fell badly: try again (or push it over)."""
        g, o = self.grasp, p["objects"][self.obj]
        axis = g.axis if g.axis is not None else rot[:, 1]
        if self.t_phase > 15:
            if self.holds(p):
                self._set(PickPhase.DONE)
                return None
            if self.topple is not None and not g.toppled and o["aabb"][1][2] - o["aabb"][0][2] > 0.08:
                g.toppled = True  # standing in the drawer, too tall: push it over
                self._set(PickPhase.TOPPLE_ABOVE)
                return move(ctx, eef, axis, CLOSE)
            self.grasp = Grasp()
            self.attempts += 1
            self._set(PickPhase.ALIGN if self.attempts < MAX_ATTEMPTS else PickPhase.DONE)
        return move(ctx, eef + np.array([0, 0, 0.1]), axis, OPEN)

    def _topple_step(self, p, eef, ctx) -> np.ndarray:
        """Push a tall object standing in a drawer over along ``self.topple``: closed fingers against its upper
        part on the far side, moved through where it stands."""
        o = p["objects"][self.obj]
        lo, hi = o["aabb"]
        c = (lo + hi) / 2
        t = self.topple
        side = same_way(np.array([-t[1], t[0], 0.0]), ctx.rot, ctx.q)
        start = c - t * (0.5 * float((hi - lo) @ t) + 0.02)
        start[2] = hi[2] - 0.03
        if self.phase is PickPhase.TOPPLE_ABOVE:
            above = start + UP * 0.06
            if np.linalg.norm(above - eef) < 0.01 or self.t_phase > 40:
                self._set(PickPhase.TOPPLE_DOWN)
            return move(ctx, above, side, CLOSE)
        if self.phase is PickPhase.TOPPLE_DOWN:
            if np.linalg.norm(start - eef) < 0.008 or self.t_phase > 25:
                self._set(PickPhase.TOPPLE_PUSH)
            return move(ctx, start, side, CLOSE, max_speed=0.6)
        # TOPPLE_PUSH: until it lies (its box lower than wide) or the push ran its course
        if hi[2] - lo[2] < 0.6 * float(np.max(hi[:2] - lo[:2])) or self.t_phase > 30:
            self._set(PickPhase.RETREAT)
        target = eef + t * 0.03
        target[2] = start[2]
        return move(ctx, target, side, CLOSE, max_speed=0.5)

    def _holding(self, p, eef, finger_gap) -> bool:
        if self.phase in (PickPhase.STAGE, PickPhase.LEVEL, PickPhase.INSERT):
            return bool(finger_gap > CLOSED_ON_NOTHING)  # turning with the hand: the offset turns too; the fingers tell
        drift = np.linalg.norm(eef - np.asarray(p["objects"][self.obj]["pos"]) - self.grasp.offset)
        return bool(drift < (0.10 if self.grasp.pivots else 0.03) and finger_gap > CLOSED_ON_NOTHING)

    def _retry(self, ctx) -> np.ndarray:
        self.attempts += 1
        self.grasp = Grasp()
        self._set(PickPhase.ALIGN if self.attempts < MAX_ATTEMPTS else PickPhase.DONE)
        return move(ctx, ctx.eef + np.array([0, 0, 0.05]), ctx.rot[:, 1], OPEN)


@dataclass(slots=True)
class SideEntry:
    """In(obj, a region under its fixture's roof, open on one side: a shelf's compartment): how to slide the
    object in sideways (PickPlace's STAGE, LEVEL, INSERT, BACK), and the state of one try at it. Held by its
    top and hanging below the fingers, the object is turned with the hand (about the finger axis) until the
    hand points into the region; the object then sticks out ahead of the fingertips, on its edge, and goes in
    while the hand stays outside. An object held by its long handle (a pan) goes in flat (``_flat_step``)."""

    u: np.ndarray  # the entry direction (horizontal, into the region)
    c: np.ndarray  # the region's centre
    mid: np.ndarray  # the opening's middle
    floor: float
    on_table: bool  # the floor is the table's top
    top: float
    reach: float  # how far the object will stick out past the fingertips
    mouth: float  # the fixture's open face, along u
    fa: np.ndarray  # the finger axis across u
    hand_axis: np.ndarray | None = None  # the finger axis to carry it in with (``_entry_axis``), chosen once
    level_hist: list[float] = field(default_factory=list)  # eef heights in LEVEL (stall check)
    loose: bool = False  # turned but stuck above the height in LEVEL: the hand may tilt
    raise_z: float = 0.0  # stuck going in: this much higher
    ins_hist: list[float] = field(default_factory=list)  # progress along u in INSERT (stall check)
    lead: float | None = None  # flat: from the fingers to the object's far edge

    @classmethod
    def plan(cls, p, obj: str, dest: str, relation: str, eef) -> "SideEntry | None":
        site = p["sites"].get(dest)
        if relation != "in" or site is None or site.get("side_entry") is None:
            return None
        u = flat(np.asarray(site["side_entry"], dtype=np.float64))
        o = p["objects"][obj]
        f = p["objects"][site["parent"]]
        half = np.abs(site["xmat"]) @ site["size"]
        c = np.asarray(site["pos"], dtype=np.float64)
        mid = np.asarray(site.get("side_mid", c), dtype=np.float64)
        reach = float(eef[2] - o["aabb"][0][2])  # how far the object will stick out past the fingertips
        # the fixture's open face along u: its box's, unless something sticks out in front of the opening (an
        # open door): then the region's near face, 1 cm out
        mouth = max(float(min(f["aabb"][0] @ u, f["aabb"][1] @ u)), float(c @ u - np.abs(u) @ half) - 0.01)
        # a shelf's bottom layer reaches below the table top in LIBERO's region boxes: the floor is the table there
        table = table_height(p)
        floor = max(float(c[2] - half[2]), min(table, float(c[2])))
        on_table = bool(floor < table + 0.005)
        return cls(u=u, c=c, mid=mid, floor=floor, on_table=on_table, top=float(c[2] + half[2]), reach=reach,
                   mouth=mouth, fa=flat(np.cross(UP, u)))

    def step(self, s: PickPlace, p, eef, rot, ctx, lift_z) -> np.ndarray:
        o = p["objects"][s.obj]
        if "handle" in o:  # held flat by its long handle (a pan): no turn; the pan ahead of the hand, pushed in
            return self._flat_step(s, p, eef, rot, ctx, lift_z)
        u = self.u
        side = (o["aabb"][0] + o["aabb"][1]) / 2 - eef
        if self.hand_axis is None:
            self.hand_axis = self._entry_axis(p, s.dest, side @ rot[:, 1], same_way(self.fa, rot, ctx.q))
        fa = self.hand_axis
        # the object's middle on the opening's middle across u (a mug held by its rim is off the hand's centre;
        # turning about the finger axis keeps that offset)
        lateral = self.mid - (self.mid @ u) * u - (side @ fa) * fa
        # fingertips here: the object 3 cm short of the mouth (the wrist, farther back, stays clear of the table's clutter)
        stage = lateral + u * (self.mouth - self.reach - 0.03)
        if s.phase is PickPhase.STAGE:  # over the staging point, still pointing down, fingers across u
            target = np.array([stage[0], stage[1], lift_z])
            if (np.linalg.norm((target - eef)[:2]) < 0.015 and yaw_error(rot, fa) < 0.08) or s.t_phase > 80:
                s._set(PickPhase.LEVEL)
            return move(ctx, target, fa, CLOSE, max_speed=0.8)
        # the object's underside just above the region's floor, once the hand has turned most of the way
        turn_err = float(np.linalg.norm(Rotation.from_matrix(hand_rotation(fa, u) @ rot.T).as_rotvec()))
        # raise_z: stuck going in (the drooping object rubs on the floor's lip): a bit higher
        z = eef[2] - (float(o["aabb"][0][2]) - (self.floor + 0.012 + self.raise_z)) if turn_err < 0.3 else lift_z
        if s.phase is PickPhase.LEVEL:
            target = np.array([stage[0], stage[1], z])
            self.level_hist.append(float(eef[2]))
            # turned but stuck above the height (the OSC's turning and lowering torques cancel): let it tilt
            self.loose = self.loose or (turn_err < 0.3 and len(self.level_hist) > 10
                                        and abs(self.level_hist[-10] - eef[2]) < 0.002 and abs(eef[2] - z) > 0.01)
            if (turn_err < 0.08 and abs(eef[2] - z) < 0.01) or (self.loose and abs(eef[2] - z) < 0.008) \
                    or s.t_phase > 90:
                s._set(PickPhase.INSERT)
            return move(ctx, target, fa, CLOSE, pointing=u, max_speed=0.6, loose=self.loose)
        if s.phase is PickPhase.INSERT:  # along u until the fingertips reach the mouth
            tip = self.mouth - 0.012
            self.ins_hist.append(float(eef @ u))
            stalled = len(self.ins_hist) > 8 and self.ins_hist[-1] - self.ins_hist[-8] < 0.003
            if stalled and self.raise_z < 0.02 and eef @ u < tip - 0.02:
                self.raise_z = self.raise_z + 0.01
                self.ins_hist = []
            elif eef @ u > tip - 0.004 or stalled or s.t_phase > 80:
                s._set(PickPhase.RELEASE)
            target = lateral + u * tip
            target[2] = z
            return move(ctx, target, fa, CLOSE, pointing=u, max_speed=0.4, loose=self.loose)
        # BACK: out along -u with the fingers open and the hand level, then the usual retreat
        if s.t_phase > 12:
            s._set(PickPhase.RETREAT)
        return move(ctx, eef - u * 0.08, fa, OPEN, pointing=u, max_speed=0.6)

    def _entry_axis(self, p, dest: str, offset: float, preferred: np.ndarray) -> np.ndarray:
        """The finger axis (+-across u) to carry the object in with: the object sits ``offset`` along the hand's
        finger axis, so the hand (21 cm along it) lands on one side of the opening or the other; of the two,
        the one whose hand stays off the fixture's moving parts standing in front (an open door)."""
        u = self.u
        owner = p["sites"][dest].get("parent")
        boxes = [a["box"] for a in p["articulations"].values() if a["owner"] == owner and "box" in a]

        def hits(F):
            eef_lat = self.mid - (self.mid @ u) * u - offset * F
            base = eef_lat + u * (self.mouth - 0.06)
            pts = [base + t * 0.105 * F for t in np.linspace(-1, 1, 9)]
            return any(np.all(q[:2] > b[0][:2] - 0.02) and np.all(q[:2] < b[1][:2] + 0.02) for q in pts for b in boxes)

        return -preferred if hits(preferred) and not hits(-preferred) else preferred

    def _flat_step(self, s: PickPlace, p, eef, rot, ctx, lift_z) -> np.ndarray:
        """``step`` for an object held by its long handle: the hand stays pointing down and turns about the
        vertical so the object lies ahead of it along u; lowered to just above the region's floor, then moved
        along u until the object's middle is at the region's (the hand stops short of the mouth)."""
        u = self.u
        o = p["objects"][s.obj]
        fa = same_way(flat(np.cross(UP, u)), rot, ctx.q)
        pos = np.asarray(o["pos"], dtype=np.float64)
        ext = o["local_aabb"][1] - o["local_aabb"][0]
        if self.lead is None:  # from the fingers to the object's far edge
            self.lead = float(np.linalg.norm((pos - eef)[:2]) + 0.5 * min(ext[0], ext[1]))
        lateral = self.mid - (self.mid @ u) * u
        stage = lateral + u * (self.mouth - self.lead - 0.03)
        # its underside just above the floor; where the floor is the table (no board's edge to pass over), the hand
        # as high above it as above the table at the grasp: the pan, which tips about the fingers while it hangs
        # from its handle, comes down on its low side and is set level by the table (libero_90 42)
        z = eef[2] - (float(o["aabb"][0][2]) - (self.floor + 0.012))
        if self.on_table:
            grip_height = s.grasp.grip_height
            z = self.floor + (grip_height if grip_height is not None else float(eef[2] - o["aabb"][0][2])) + 0.004
        if s.phase is PickPhase.STAGE:
            target = np.array([stage[0], stage[1], lift_z])
            if (np.linalg.norm((target - eef)[:2]) < 0.015 and yaw_error(rot, fa) < 0.06) or s.t_phase > 80:
                s._set(PickPhase.LEVEL)
            return move(ctx, target, fa, CLOSE, max_speed=0.6, free_tilt=True)
        if s.phase is PickPhase.LEVEL:  # down to the floor's height, still short of the mouth
            target = np.array([stage[0], stage[1], z])
            if abs(eef[2] - z) < 0.008 or s.t_phase > 60:
                s._set(PickPhase.INSERT)
            return move(ctx, target, fa, CLOSE, max_speed=0.5, free_tilt=True)
        if s.phase is PickPhase.INSERT:
            stop = min(float(eef @ u + (self.c - pos) @ u), self.mouth - 0.045)
            self.ins_hist.append(float(eef @ u))
            stalled = len(self.ins_hist) > 8 and self.ins_hist[-1] - self.ins_hist[-8] < 0.003
            if eef @ u > stop - 0.005 or stalled or s.t_phase > 80:
                s._set(PickPhase.RELEASE)
            target = eef + u * (stop - eef @ u)
            target[2] = z
            return move(ctx, target, fa, CLOSE, max_speed=0.4, free_tilt=True)
        if s.t_phase > 10:  # BACK: up and out along -u
            s._set(PickPhase.RETREAT)
        return move(ctx, eef - u * 0.05 + UP * 0.05, fa, OPEN, max_speed=0.6)


# -- articulated fixtures -------------------------------------------------------------------------
class PullPhase(StrEnum):  # PullHandle
    START = "start"
    LIFT = "lift"
    HOOK_ABOVE = "hook-above"
    HOOK_IN = "hook-in"
    HOOK_DOWN = "hook-down"
    HOOK_PULL = "hook-pull"
    HOOK_RETREAT = "hook-retreat"
    ALIGN = "align"
    APPROACH = "approach"
    CLOSE = "close"
    PULL = "pull"
    RELEASE = "release"
    RETREAT = "retreat"
    UNLEVEL = "unlevel"
    DONE = "done"


HOOK_PHASES = (PullPhase.HOOK_ABOVE, PullPhase.HOOK_IN, PullPhase.HOOK_DOWN, PullPhase.HOOK_PULL, PullPhase.HOOK_RETREAT)


class PullHandle(JointSkill):
    """Open a drawer: hand level, fingers pointing into the cabinet and closing vertically across the handle
    bar; pull along the slide until the joint is past LIBERO's open threshold; release and back off."""

    name = "pull"
    Phase = PullPhase
    kind = "open"

    def __init__(self, goal_index, joint: str):
        super().__init__(goal_index, joint)
        self.vertical = UP  # the level hand's finger axis (``level_finger_axis``; flipped at the wrist's stop)
        self.flipped = False
        self.hook_axis: np.ndarray | None = None  # a low handle's finger axis, chosen once

    def _step(self, ctx):
        a = ctx.p["articulations"][self.joint]
        u = flat(a["open_dir"])
        lo, hi = a["handle"]
        c = (lo + hi) / 2
        point = c.copy()
        point[:2] = c[:2] - u[:2] * 0.004  # the pads' centre a little behind the bar's middle
        point += u * 0.0
        pointing = -u
        if self._begin(ctx.p, PullPhase.LIFT):
            return None
        if self.phase is PullPhase.LIFT:  # rise clear of the scene before turning the hand level
            target = np.array([ctx.eef[0], ctx.eef[1], max(ctx.eef[2], hi[2] + 0.10)])
            if ctx.eef[2] > hi[2] + 0.05 or self.t_phase > 30:
                owner = ctx.p["objects"].get(a.get("owner"))
                low = owner is not None and c[2] - float(owner["aabb"][0][2]) < LOW_HANDLE
                self._set(PullPhase.HOOK_ABOVE if low else PullPhase.ALIGN)
                self.vertical = level_finger_axis(ctx, pointing)
            return move(ctx, target, ctx.rot[:, 1], OPEN)
        if self.phase in HOOK_PHASES:
            return self._hook_step(ctx, a, u, lo, hi, c)
        vertical = self.vertical
        if self.phase is PullPhase.ALIGN:  # in front of the handle, level, at its height
            front = point + u * 0.12
            err = np.linalg.norm(front - ctx.eef)
            rot_err = np.linalg.norm(Rotation.from_matrix(hand_rotation(vertical, pointing) @ ctx.rot.T).as_rotvec())
            if ctx.q is not None and abs(float(ctx.q[6])) > WRIST_LIMIT - 0.05 and rot_err > 0.1 \
                    and not self.flipped:
                self.vertical, self.flipped = -vertical, True  # the wrist ran into its stop: the other way round
            if (err < 0.01 and rot_err < 0.08) or self.t_phase > 90:
                self._set(PullPhase.APPROACH)
            target = front if rot_err < 0.5 else np.array([front[0], front[1], max(front[2], ctx.eef[2])]) + u * 0.05
            return move(ctx, target, vertical, OPEN, pointing=pointing, max_speed=1.0)
        if self.phase is PullPhase.APPROACH:
            if np.linalg.norm(point - ctx.eef) < 0.006 or self.t_phase > 40:
                self._set(PullPhase.CLOSE)
            return move(ctx, point, vertical, OPEN, pointing=pointing, max_speed=0.7)
        if self.phase is PullPhase.CLOSE:
            if self.t_phase >= 10:
                self._set(PullPhase.PULL)
                self.start_q = a["qpos"]
            return move(ctx, point, vertical, CLOSE, pointing=pointing)
        if self.phase is PullPhase.PULL:
            lim = a["range"]
            done = self.holds(ctx.p) and abs(a["qpos"] - (lim[0] if np.mean(a["open_ranges"]) < 0 else lim[1])) < 0.012
            if done or self.t_phase > 80:
                self._set(PullPhase.RELEASE)
            return move(ctx, point + u * 0.05, vertical, CLOSE, pointing=pointing, max_speed=0.8)
        if self.phase is PullPhase.RELEASE:
            if self.t_phase >= 5:
                self._set(PullPhase.RETREAT)
            return move(ctx, ctx.eef, vertical, OPEN, pointing=pointing)
        if self.phase is PullPhase.RETREAT:
            if self.t_phase > 8:
                if self.holds(ctx.p):
                    self._set(PullPhase.UNLEVEL)
                else:
                    self.attempts += 1
                    self._set(PullPhase.LIFT if self.attempts < MAX_ATTEMPTS else PullPhase.UNLEVEL)
            return move(ctx, ctx.eef + u * 0.06 + UP * 0.03, vertical, OPEN, pointing=pointing, max_speed=0.4)
        if self.phase is PullPhase.UNLEVEL:  # point the hand down again, clear of the drawer, for what comes next
            side = flat(np.cross(DOWN, ctx.rot[:, 0]))  # the least turn: keep the hand's x axis
            rot_err = np.linalg.norm(Rotation.from_matrix(hand_rotation(side) @ ctx.rot.T).as_rotvec())
            if rot_err < 0.15 or self.t_phase > 40:
                self._set(PullPhase.DONE if self.holds(ctx.p) or self.attempts >= MAX_ATTEMPTS else PullPhase.LIFT)
                return None if self.phase is PullPhase.DONE else move(ctx, ctx.eef, side, OPEN)
            target = np.array([ctx.eef[0], ctx.eef[1], max(ctx.eef[2], hi[2] + 0.08)])
            return move(ctx, target, side, OPEN, max_speed=0.5)
        return None

    def _hook_step(self, ctx, a, u, lo, hi, c):
        """A handle too low for the level hand (a bottom drawer's, 4 cm above the table: the level hand is 21 cm
        tall across its finger axis and its palm meets the table; from above, the drawer above's bar is in the
        way and the 1.6 cm gap behind the bar is narrower than a finger). The closed fingers, in line with the
        bar and pointing into the cabinet 60 degrees below level, are set on the bar's top just behind its
        middle and pressed down while the hand draws back along the slide: the fingertips hold the bar by
        friction and the drawer comes out with them (KITCHEN_SCENE1 bottom drawer: open in about 140 steps)."""
        pointing = -u * np.cos(HOOK_PITCH) + DOWN * np.sin(HOOK_PITCH)
        if self.hook_axis is None:  # of the two ways round, the one that turns the wrist less
            side = np.array([-u[1], u[0], 0.0])
            self.hook_axis = side if ctx.q is None or wrist_after(ctx, side, pointing) <= wrist_after(
                ctx, -side, pointing) else -side
        along = self.hook_axis
        back = min(lo @ u, hi @ u)  # the bar's back face along the opening direction
        grip = c.copy()
        grip[:2] = c[:2] + u[:2] * (back - c @ u - 0.004)
        grip[2] = hi[2] - 0.004
        if self.phase is PullPhase.HOOK_ABOVE:
            target = grip + u * 0.06 + UP * 0.03
            rot_err = np.linalg.norm(Rotation.from_matrix(hand_rotation(along, pointing) @ ctx.rot.T).as_rotvec())
            if (np.linalg.norm(target - ctx.eef) < 0.01 and rot_err < 0.15) or self.t_phase > 80:
                self._set(PullPhase.HOOK_IN)
            return move(ctx, target, along, CLOSE, pointing=pointing)
        if self.phase is PullPhase.HOOK_IN:  # level, in over the bar (under the drawer above's bar)
            target = grip + UP * 0.03
            if np.linalg.norm(target - ctx.eef) < 0.006 or self.t_phase > 30:
                self._set(PullPhase.HOOK_DOWN)
            return move(ctx, target, along, CLOSE, pointing=pointing, max_speed=0.5)
        if self.phase is PullPhase.HOOK_DOWN:  # onto the bar: the fingertips come to rest on its top
            if np.linalg.norm(grip - ctx.eef) < 0.006 or self.t_phase > 30:
                self._set(PullPhase.HOOK_PULL)
            return move(ctx, grip, along, CLOSE, pointing=pointing, max_speed=0.5)
        if self.phase is PullPhase.HOOK_PULL:
            if self.holds(ctx.p):
                self.hold_steps += 1
            if self.hold_steps >= 4 or self.t_phase > 150:
                self.hold_steps = 0
                self._set(PullPhase.HOOK_RETREAT)
            target = ctx.eef + u * 0.03
            target[2] = grip[2] - 0.04  # press down: friction on the bar's top does the pulling
            return move(ctx, target, along, CLOSE, pointing=pointing, max_speed=0.5)
        if self.phase is PullPhase.HOOK_RETREAT:  # up and back, still tilted (turned level here, the palm meets the table)
            if self.t_phase > 10:
                if not self.holds(ctx.p):
                    self.attempts += 1
                self._set(PullPhase.UNLEVEL if self.holds(ctx.p) or self.attempts >= MAX_ATTEMPTS else PullPhase.LIFT)
            return move(ctx, ctx.eef + u * 0.03 + UP * 0.06, along, CLOSE, pointing=pointing, max_speed=0.6)
        return None


class PushHandlePhase(StrEnum):  # PushHandle
    START = "start"
    ALIGN = "align"
    DESCEND = "descend"
    PUSH = "push"
    RETREAT = "retreat"
    DONE = "done"


class PushHandle(JointSkill):
    """Close a drawer: hand down, fingers closed and in line with the handle bar, at the bar's height in
    front of it; push along the slide until LIBERO's close check holds; back off."""

    name = "push-drawer"
    Phase = PushHandlePhase
    kind = "close"

    def _step(self, ctx):
        a = ctx.p["articulations"][self.joint]
        u = flat(a["open_dir"])
        lo, hi = a["handle"]
        c = (lo + hi) / 2
        outer = max(lo @ u, hi @ u)  # the bar's front face along the opening direction
        along = same_way(np.array([-u[1], u[0], 0.0]), ctx.rot, ctx.q)  # finger axis across the push: a paddle
        front = c + u * (outer - c @ u + 0.03)
        front[2] = c[2]
        tilt = DOWN - u * TILT  # fingers lean into the push: the wrist and forearm stay back and high
        if self._begin(ctx.p, PushHandlePhase.ALIGN):
            return None
        if self.phase is PushHandlePhase.ALIGN:  # above the point in front of the handle
            above = front + np.array([0, 0, 0.10])
            if np.linalg.norm((above - ctx.eef)[:2]) < 0.01 or self.t_phase > 80:
                self._set(PushHandlePhase.DESCEND)
            return move(ctx, above, along, CLOSE, pointing=tilt)
        if self.phase is PushHandlePhase.DESCEND:
            if np.linalg.norm(front - ctx.eef) < 0.01 or self.t_phase > 40:
                self._set(PushHandlePhase.PUSH)
            return move(ctx, front, along, CLOSE, max_speed=0.6, pointing=tilt)
        if self.phase is PushHandlePhase.PUSH:
            if self.holds(ctx.p) and self.t_phase > 3:
                self.hold_steps += 1
            if self.hold_steps >= 3 or self.t_phase > 80:
                self._set(PushHandlePhase.RETREAT)
            target = ctx.eef - u * 0.05
            target[2] = c[2]
            return move(ctx, target, along, CLOSE, max_speed=0.6, pointing=tilt)
        if self.phase is PushHandlePhase.RETREAT:
            return self._retreat(ctx, grip=CLOSE, direction=(u + UP) / np.sqrt(2))
        return None


class KnobPhase(StrEnum):  # TurnKnob
    START = "start"
    ALIGN = "align"
    DESCEND = "descend"
    CLOSE = "close"
    TURN = "turn"
    RELEASE = "release"
    RETREAT = "retreat"
    DONE = "done"


class TurnKnob(JointSkill):
    """Turn a knob (stove): pinch its bar from above and turn the wrist about the knob's axis until the joint
    is past LIBERO's turn-on (or turn-off) threshold; release and lift."""

    name = "knob"
    Phase = KnobPhase

    def __init__(self, goal_index, joint: str, kind: str = "turnon"):
        super().__init__(goal_index, joint)
        self.kind = kind

    def _step(self, ctx):
        a = ctx.p["articulations"][self.joint]
        lo, hi = a["handle"]
        if self.phase is KnobPhase.START:
            if self.holds(ctx.p):
                self._set(KnobPhase.DONE)
                return None
            ext = hi - lo
            long_axis = np.array([1.0, 0, 0]) if ext[0] >= ext[1] else np.array([0, 1.0, 0])
            axis = np.array([-long_axis[1], long_axis[0], 0.0])  # close across the bar
            if axis @ ctx.rot[:, 1] < 0:
                axis = -axis
            anchor = a["anchor"]
            c = (lo + hi) / 2
            self.point = np.array([anchor[0], anchor[1], hi[2] - 0.018]) if np.linalg.norm((c - anchor)[:2]) < 0.02 \
                else np.array([c[0], c[1], hi[2] - 0.018])
            self.axis0, self.angle = axis, 0.0
            target = (a["turnon_ranges"] if self.kind == "turnon" else a["turnoff_ranges"]) or [0.5]
            self.sign = 1.0 if np.mean(target) > a["qpos"] else -1.0
            self.sign *= float(np.sign(a["axis"][2]) or 1.0)
            self._set(KnobPhase.ALIGN)
        axis = Rotation.from_rotvec([0, 0, self.angle]).apply(self.axis0)
        if self.phase is KnobPhase.ALIGN:
            above = self.point + np.array([0, 0, 0.08])
            if (np.linalg.norm((above - ctx.eef)[:2]) < 0.008 and yaw_error(ctx.rot, axis) < 0.06) or self.t_phase > 80:
                self._set(KnobPhase.DESCEND)
            return move(ctx, above, axis, OPEN)
        if self.phase is KnobPhase.DESCEND:
            if np.linalg.norm(self.point - ctx.eef) < 0.006 or self.t_phase > 40:
                self._set(KnobPhase.CLOSE)
            return move(ctx, self.point, axis, OPEN, max_speed=0.5)
        if self.phase is KnobPhase.CLOSE:
            if self.t_phase >= 10:
                self._set(KnobPhase.TURN)
            return move(ctx, self.point, axis, CLOSE)
        if self.phase is KnobPhase.TURN:
            margin = 0.35 if self.kind == "turnon" else 0.0
            q = a["qpos"]
            lim = min(a["turnon_ranges"] or [0.5]) + margin
            if (self.holds(ctx.p) and (self.kind != "turnon" or q >= lim)) or self.t_phase > 60:
                self._set(KnobPhase.RELEASE)
            self.angle = float(np.clip(self.angle + self.sign * 0.06, -1.6, 1.6))
            return move(ctx, self.point, Rotation.from_rotvec([0, 0, self.angle]).apply(self.axis0), CLOSE)
        if self.phase is KnobPhase.RELEASE:
            if self.t_phase >= 8:
                self._set(KnobPhase.RETREAT)
            return move(ctx, self.point, axis, OPEN)
        if self.phase is KnobPhase.RETREAT:
            out = self._retreat(ctx)
            if self.phase is KnobPhase.START:
                self.angle = 0.0
            return out
        return None


class PushDoorPhase(StrEnum):  # PushDoor
    START = "start"
    LIFT = "lift"
    ALIGN = "align"
    DESCEND = "descend"
    PUSH = "push"
    RETREAT = "retreat"
    DONE = "done"


class PushDoor(JointSkill):
    """Close a hinged door (a microwave's): the hand pointing down, fingers closed and along the door, lowered
    beside the open door's free half on the side away from the frame, then moved round the hinge with the door
    (re-aimed at the door's current angle every step) until LIBERO's close check holds; back off."""

    name = "push-door"
    Phase = PushDoorPhase
    kind = "close"

    def _frame(self, p):
        """Door direction (hinge -> free edge, horizontal), push direction (the way the free edge moves as
        it closes), the door's reach from the hinge, its top, and the hinge."""
        a = p["articulations"][self.joint]
        lo, hi = a["box"]
        anchor = np.asarray(a["anchor"])
        e = flat((lo + hi) / 2 - anchor)
        target = np.mean(a["close_ranges"] or [0.0])
        sign = 1.0 if target > a["qpos"] else -1.0
        t = flat(sign * np.cross(a["axis"], e))
        corners = np.array([[x, y] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])]) - anchor[:2]
        length = float(np.max(corners @ e[:2]))
        return e, t, length, float(hi[2]), anchor

    def _step(self, ctx):
        e, t, length, top, anchor = self._frame(ctx.p)
        along = same_way(e, ctx.rot, ctx.q)
        z = top - 0.035
        radius = 0.6 * length

        def behind(gap):  # a point beside the free half of the door, ``gap`` behind its plane along -t
            q = anchor + e * radius - t * gap
            return np.array([q[0], q[1], z])

        if self._begin(ctx.p, PushDoorPhase.LIFT):
            return None
        if self.phase is PushDoorPhase.LIFT:  # clear of the door's top before moving over to it
            if ctx.eef[2] > top + 0.04 or self.t_phase > 30:
                self._set(PushDoorPhase.ALIGN)
            return move(ctx, np.array([ctx.eef[0], ctx.eef[1], top + 0.07]), ctx.rot[:, 1], CLOSE)
        if self.phase is PushDoorPhase.ALIGN:
            above = behind(0.10) + np.array([0, 0, top + 0.06 - z])
            if (np.linalg.norm((above - ctx.eef)[:2]) < 0.01 and yaw_error(ctx.rot, along) < 0.1) or self.t_phase > 80:
                self._set(PushDoorPhase.DESCEND)
            return move(ctx, above, along, CLOSE)
        if self.phase is PushDoorPhase.DESCEND:
            if abs(ctx.eef[2] - z) < 0.008 or self.t_phase > 40:
                self._set(PushDoorPhase.PUSH)
            return move(ctx, behind(0.10), along, CLOSE, max_speed=0.6)
        if self.phase is PushDoorPhase.PUSH:
            if self.holds(ctx.p):
                self.hold_steps += 1
            if self.hold_steps >= 3 or self.t_phase > 120:
                self._set(PushDoorPhase.RETREAT)
            # on the door's arc, pressing a little past the door's plane
            rel = ctx.eef - anchor
            r = float(np.hypot(rel[0], rel[1]))
            target = ctx.eef + t * 0.04 + e * (radius - r) * 0.5
            target[2] = z
            return move(ctx, target, along, CLOSE, max_speed=0.6)
        if self.phase is PushDoorPhase.RETREAT:
            return self._retreat(ctx, grip=CLOSE, direction=(UP - t) / np.sqrt(2))
        return None


class PullDoorPhase(StrEnum):  # PullDoor
    START = "start"
    LIFT = "lift"
    ALIGN = "align"
    DESCEND = "descend"
    CLOSE = "close"
    PULL = "pull"
    RELEASE = "release"
    RETREAT = "retreat"
    DONE = "done"


class PullDoor(JointSkill):
    """Open a hinged door (a microwave's) by its handle bar: the hand pointing down, fingers open along the
    door, lowered round the vertical bar and closed on it below its upper mount; then carried round the hinge
    (target: the bar's position a little further open, the fingers turning with the door) until the joint is
    past LIBERO's open threshold; release and back off."""

    name = "pull-door"
    Phase = PullDoorPhase
    kind = "open"

    def _bar(self, p):
        """Where to pinch the bar (its upper part: lower, the hand would sit on the upper mount), the door's top."""
        a = p["articulations"][self.joint]
        bar = np.array(a["handle_pos"], dtype=np.float64)
        bar[2] += 0.045
        return bar, float(a["box"][1][2])

    def _step(self, ctx):
        a = ctx.p["articulations"][self.joint]
        anchor, axis = np.asarray(a["anchor"]), np.asarray(a["axis"])
        bar, top = self._bar(ctx.p)
        radial = flat(bar - anchor)
        along = same_way(radial, ctx.rot, ctx.q)
        sign = -1.0 if np.mean(a["open_ranges"]) < a["qpos"] else 1.0
        if self._begin(ctx.p, PullDoorPhase.LIFT):
            return None
        if self.phase is PullDoorPhase.LIFT:
            if ctx.eef[2] > top + 0.04 or self.t_phase > 30:
                self._set(PullDoorPhase.ALIGN)
            return move(ctx, np.array([ctx.eef[0], ctx.eef[1], top + 0.07]), ctx.rot[:, 1], OPEN)
        if self.phase is PullDoorPhase.ALIGN:
            above = np.array([bar[0], bar[1], top + 0.06])
            if (np.linalg.norm((above - ctx.eef)[:2]) < 0.008 and yaw_error(ctx.rot, along) < 0.06) or self.t_phase > 80:
                self._set(PullDoorPhase.DESCEND)
            return move(ctx, above, along, OPEN)
        if self.phase is PullDoorPhase.DESCEND:
            if np.linalg.norm(bar - ctx.eef) < 0.008 or self.t_phase > 40:
                self._set(PullDoorPhase.CLOSE)
            return move(ctx, bar, along, OPEN, max_speed=0.5)
        if self.phase is PullDoorPhase.CLOSE:
            if self.t_phase >= 10:
                self._set(PullDoorPhase.PULL)
            return move(ctx, bar, along, CLOSE)
        if self.phase is PullDoorPhase.PULL:
            q = a["qpos"]
            edge = max(a["open_ranges"]) if sign < 0 else min(a["open_ranges"])
            if sign * (q - edge) > 0.15 or self.t_phase > 150:  # well past the threshold: it stays open
                self._set(PullDoorPhase.RELEASE)
            elif ctx.finger_gap < CLOSED_ON_NOTHING:  # lost the bar
                self.attempts += 1
                self._set(PullDoorPhase.RELEASE)
            # the bar's place a little further round the hinge; the fingers turn with the door
            turn = Rotation.from_rotvec(axis * sign * 0.25)
            target = anchor + turn.apply(bar - anchor)
            return move(ctx, target, turn.apply(along), CLOSE, max_speed=0.6, free_tilt=True)
        if self.phase is PullDoorPhase.RELEASE:
            if self.t_phase >= 6:
                self._set(PullDoorPhase.RETREAT)
            return move(ctx, ctx.eef, along, OPEN)
        if self.phase is PullDoorPhase.RETREAT:
            return self._retreat(ctx, grip=OPEN)
        return None


class PushPhase(StrEnum):  # PushObject, Nudge, Drag
    START = "start"
    ALIGN = "align"
    DESCEND = "descend"
    PUSH = "push"
    LIFT = "lift"
    RETREAT = "retreat"
    DONE = "done"


class PushObject(Skill):
    """Slide a flat rimmed object (a plate) over the table onto a region: closed fingertips lowered inside it
    near the rim facing the region, then moved towards the region so they press that rim from the inside
    (re-aimed every step; re-placed when the object slips away); stop when LIBERO's On holds. From the inside
    the hand needs no room around the object (a cabinet behind a plate does not block it)."""

    name = "push"
    Phase = PushPhase

    def __init__(self, goal_index, obj: str, region: str):
        super().__init__(goal_index)
        self.obj, self.region = obj, region

    def _geometry(self, p):
        o = p["objects"][self.obj]
        lo, hi = o["aabb"]
        c = (lo + hi) / 2
        goal = np.asarray(p["sites"][self.region]["pos"])
        d = flat(goal - c)
        half = 0.5 * float(min(hi[0] - lo[0], hi[1] - lo[1]))
        return c, goal, d, half, float(lo[2]) + 0.009, float(hi[2])

    def _step(self, ctx):
        c, goal, d, half, z, top = self._geometry(ctx.p)
        side = same_way(np.array([-d[1], d[0], 0.0]), ctx.rot)
        inside = c + d * max(half - 0.04, 0.0)
        inside[2] = z
        if self._begin(ctx.p, PushPhase.ALIGN):
            return None
        if self.phase is PushPhase.ALIGN:
            above = inside.copy()
            above[2] = top + 0.06
            if np.linalg.norm((above - ctx.eef)[:2]) < 0.01 or self.t_phase > 80:
                self._set(PushPhase.DESCEND)
            return move(ctx, above, side, CLOSE)
        if self.phase is PushPhase.DESCEND:
            if abs(ctx.eef[2] - z) < 0.006 or self.t_phase > 40:
                self._set(PushPhase.PUSH)
            return move(ctx, inside, side, CLOSE, max_speed=0.6)
        if self.phase is PushPhase.PUSH:
            rel = ctx.eef - c
            lateral = float(rel @ side)
            if self.holds(ctx.p) and np.linalg.norm((goal - c)[:2]) < 0.015:
                self._set(PushPhase.RETREAT)
            elif abs(lateral) > 0.03 or np.linalg.norm(rel[:2]) > half + 0.01 or self.t_phase > 150:
                self.attempts += 1
                self._set(PushPhase.LIFT if self.attempts < MAX_ATTEMPTS else PushPhase.RETREAT)
            remaining = float(np.linalg.norm((goal - c)[:2]))
            target = c + d * (half + min(0.03, remaining)) - side * lateral
            target[2] = z
            return move(ctx, target, side, CLOSE, max_speed=0.7)
        if self.phase is PushPhase.LIFT:
            if ctx.eef[2] > top + 0.04 or self.t_phase > 20:
                self._set(PushPhase.ALIGN)
            return move(ctx, np.array([ctx.eef[0], ctx.eef[1], top + 0.07]), side, CLOSE)
        if self.phase is PushPhase.RETREAT:
            return self._retreat(ctx, grip=CLOSE)
        return None


class Nudge(PushObject):
    """Slide an object a few centimetres over the table to ``goal_xy``, pushing its side from outside with the
    closed hand low (clears the sweep of a drawer about to open over it)."""

    name = "nudge"

    def __init__(self, obj: str, goal_xy: np.ndarray):
        super().__init__(None, obj, "")
        self.goal_xy = np.asarray(goal_xy, dtype=np.float64)
        self.pointing = DOWN  # the hand's pointing (tipped back beside an open drawer)
        self.d0: np.ndarray | None = None  # the push direction at the first look (done once past the goal)

    def _holds(self, p):
        o = p["objects"][self.obj]
        c = (o["aabb"][0] + o["aabb"][1]) / 2
        return bool(np.linalg.norm(c[:2] - self.goal_xy) < 0.012 or (c[:2] - self.goal_xy) @ self.d0 > 0)

    def _geometry(self, p):
        o = p["objects"][self.obj]
        lo, hi = o["aabb"]
        c = (lo + hi) / 2
        goal = np.array([self.goal_xy[0], self.goal_xy[1], c[2]])
        d = flat(goal - c)
        if self.d0 is None:
            self.d0 = d[:2]
        half = 0.5 * float(min(hi[0] - lo[0], hi[1] - lo[1]))
        return c, goal, d, half, float(lo[2]) + 0.015, float(hi[2])

    def _step(self, ctx):
        c, goal, d, half, z, top = self._geometry(ctx.p)
        side = same_way(np.array([-d[1], d[0], 0.0]), ctx.rot)
        behind = c - d * (half + 0.02)
        behind[2] = z
        if self.phase is PushPhase.START:
            if self.holds(ctx.p):
                self._set(PushPhase.DONE)
                return None
            # upright, the hand behind the object would come down on (or its arm against) an open drawer there
            # (KITCHEN_SCENE10: the pudding 7 cm in front of the open top drawer): tip the fingers back, the hand
            # leaning forward over the object, so the palm stays in front of the drawer
            self.pointing = DOWN * np.cos(NUDGE_TILT) - d * np.sin(NUDGE_TILT) \
                if any(_hand_hits_open_drawer(ctx.p, behind - d * k, side) for k in (0.0, 0.02, 0.04)) else DOWN
            self._set(PushPhase.ALIGN)
        pointing = self.pointing
        if self.phase is PushPhase.ALIGN:
            above = behind.copy()
            above[2] = top + 0.05
            if np.linalg.norm((above - ctx.eef)[:2]) < 0.01 or self.t_phase > 60:
                self._set(PushPhase.DESCEND)
            return move(ctx, above, side, CLOSE, pointing=pointing)
        if self.phase is PushPhase.DESCEND:
            if abs(ctx.eef[2] - z) < 0.008 or self.t_phase > 30:
                self._set(PushPhase.PUSH)
            return move(ctx, behind, side, CLOSE, max_speed=0.7, pointing=pointing)
        if self.phase is PushPhase.PUSH:
            if self.holds(ctx.p) or self.t_phase > 40:
                self._set(PushPhase.RETREAT)
            target = c - d * (half - 0.02)
            target[2] = z
            return move(ctx, target, side, CLOSE, max_speed=0.5, pointing=pointing)
        if self.phase is PushPhase.RETREAT:
            if self.t_phase > 6:
                self._set(PushPhase.DONE)
                return None
            return move(ctx, ctx.eef + np.array([0, 0, 0.1]) - d * 0.03, side, CLOSE, pointing=pointing)
        return None


class LayPhase(StrEnum):  # LayIn
    START = "start"
    TIP_ABOVE = "tip-above"
    TIP_DOWN = "tip-down"
    TIP_PUSH = "tip-push"
    TIP_BACK = "tip-back"
    SLIDE_ABOVE = "slide-above"
    SLIDE_DOWN = "slide-down"
    SLIDE_PUSH = "slide-push"
    RETREAT = "retreat"
    DONE = "done"


TIP_PHASES = (LayPhase.TIP_ABOVE, LayPhase.TIP_DOWN, LayPhase.TIP_PUSH, LayPhase.TIP_BACK)


class LayIn(Skill):
    """In(a tall thin object, a roofed region lower than the object stands: a shelf's bottom layer, 7 cm under
    its board, for a 12 cm book): push its top over towards the opening so it lies flat on the table, then
    slide it in along the entry direction, the closed fingertips against its near end with the hand tipped
    forward (fingertips ahead of the palm, which stays in front of the board)."""

    name = "lay-in"
    Phase = LayPhase

    def __init__(self, goal_index, obj: str, dest: str):
        super().__init__(goal_index)
        self.obj, self.dest = obj, dest
        self.floor = 0.0  # the table under it, at the start
        self.hist: list[float] = []  # the hand's progress along the entry while sliding (stall check)

    def _step(self, ctx):
        p = ctx.p
        site = p["sites"][self.dest]
        d = flat(np.asarray(site["side_entry"], dtype=np.float64))
        o = p["objects"][self.obj]
        lo, hi = o["aabb"]
        c = (lo + hi) / 2
        side = same_way(np.array([-d[1], d[0], 0.0]), ctx.rot, ctx.q)
        near = min(float(q @ d[:2]) for q in ([lo[0], lo[1]], [lo[0], hi[1]], [hi[0], lo[1]], [hi[0], hi[1]]))
        if self.phase is LayPhase.START:
            if self.holds(p):
                self._set(LayPhase.DONE)
                return None
            lying = hi[2] - lo[2] < 0.6 * float(np.max(hi[:2] - lo[:2]))
            self.floor = float(lo[2])
            self._set(LayPhase.SLIDE_ABOVE if lying else LayPhase.TIP_ABOVE)
        if self.phase in TIP_PHASES:
            # the palm (3.5 cm either side of the eef) comes down clear of the object's top edge: landing on it,
            # it pushed a book over backwards
            start = c - d * (0.5 * float((hi - lo)[:2] @ np.abs(d[:2])) + 0.04)
            start[2] = hi[2] - 0.03
            if self.phase is LayPhase.TIP_ABOVE:
                if np.linalg.norm(start + UP * 0.06 - ctx.eef) < 0.01 or self.t_phase > 50:
                    self._set(LayPhase.TIP_DOWN)
                return move(ctx, start + UP * 0.06, side, CLOSE)
            if self.phase is LayPhase.TIP_DOWN:
                if np.linalg.norm(start - ctx.eef) < 0.008 or self.t_phase > 25:
                    self._set(LayPhase.TIP_PUSH)
                return move(ctx, start, side, CLOSE, max_speed=0.6)
            if self.phase is LayPhase.TIP_PUSH:
                if hi[2] - lo[2] < 0.6 * float(np.max(hi[:2] - lo[:2])) or self.t_phase > 30:
                    self._set(LayPhase.TIP_BACK)
                target = ctx.eef + d * 0.03
                target[2] = start[2]
                return move(ctx, target, side, CLOSE, max_speed=0.5)
            if self.t_phase > 12:  # up, and let it settle
                self._set(LayPhase.SLIDE_ABOVE)
            return move(ctx, ctx.eef + UP * 0.1 - d * 0.05, side, CLOSE, max_speed=0.5)
        pointing = DOWN * np.cos(LAY_TILT) + d * np.sin(LAY_TILT)
        behind = np.array([0.0, 0.0, self.floor + 0.024])  # the tipped palm's back edge clears the table
        behind[:2] = c[:2] - d[:2] * (float(c[:2] @ d[:2]) - near + 0.035)  # the tipped fingertips clear its end
        if self.phase is LayPhase.SLIDE_ABOVE:
            above = behind + UP * 0.06
            rot_err = np.linalg.norm(Rotation.from_matrix(hand_rotation(side, pointing) @ ctx.rot.T).as_rotvec())
            if (np.linalg.norm(above - ctx.eef) < 0.01 and rot_err < 0.1) or self.t_phase > 80:
                self._set(LayPhase.SLIDE_DOWN)
            return move(ctx, above, side, CLOSE, pointing=pointing)
        if self.phase is LayPhase.SLIDE_DOWN:
            if np.linalg.norm(behind - ctx.eef) < 0.008 or self.t_phase > 30:
                self._set(LayPhase.SLIDE_PUSH)
            return move(ctx, behind, side, CLOSE, max_speed=0.5, pointing=pointing)
        if self.phase is LayPhase.SLIDE_PUSH:
            g = self.hist
            g.append(float(ctx.eef @ d))
            stalled = len(g) > 10 and g[-1] - g[-10] < 0.003
            if self.holds(p):
                self.hold_steps += 1
            if self.hold_steps >= 3 or stalled or self.t_phase > 150:
                self.hist, self.hold_steps = [], 0
                self._set(LayPhase.RETREAT)
            target = ctx.eef + d * 0.04
            target[2] = behind[2]
            # in line with its middle across d, so it goes straight (the opening is 3 times its width)
            off = c[:2] - ctx.eef[:2]
            target[:2] += off - d[:2] * float(off @ d[:2])
            return move(ctx, target, side, CLOSE, max_speed=0.5, pointing=pointing)
        if self.phase is LayPhase.RETREAT:
            if self.t_phase > 12:
                if self.holds(p):
                    self._set(LayPhase.DONE)
                    return None
                self.attempts += 1
                self._set(LayPhase.START if self.attempts < MAX_ATTEMPTS else LayPhase.DONE)
            return move(ctx, ctx.eef - d * 0.05 + UP * 0.05, side, CLOSE, max_speed=0.6, pointing=pointing)
        return None


def lays_in(p, obj: str, dest: str) -> bool:
    """Does In(obj, dest) need ``LayIn``: a roofed region entered from the side, lower than the object is tall,
    the object thin enough to lie in it?"""
    site = p["sites"].get(dest)
    if site is None or site.get("side_entry") is None or obj not in p["objects"]:
        return False
    o = p["objects"][obj]
    ext = o["local_aabb"][1] - o["local_aabb"][0]
    half = np.abs(site["xmat"]) @ site["size"]
    table = table_height(p)
    room = float(site["pos"][2] + half[2]) - max(float(site["pos"][2] - half[2]), table)
    return bool(ext[2] > room + 0.02 and min(ext[0], ext[1]) < room - 0.02 and "handle" not in o)


class Drag(Nudge):
    """A ``Nudge`` done from the inside, as ``PushObject`` slides a plate: the closed fingertips lowered inside a
    bowl near its rim on the goal's side, then moved towards the goal. For a bowl with no room beside it."""

    name = "drag"
    _step = PushObject._step

    def _geometry(self, p):
        # fingertips just above the bowl's floor: pressed onto it, they pin the bowl to the table
        c, goal, d, half, z, top = super()._geometry(p)
        return c, goal, d, half, max(z, top - 0.004), top


def clear_drawer_sweep(p, joint: str, obj: str) -> Nudge | None:
    """A ``Nudge`` that moves ``obj`` out from under the path of a drawer about to open above it, or None."""
    art = p["articulations"][joint]
    o = p["objects"][obj]
    u = flat(art["open_dir"])
    lo, hi = art["box"]
    travel = abs(max(art["open_ranges"] or [0.15], key=abs))
    sweep_lo = np.minimum(lo[:2], lo[:2] + u[:2] * travel)
    sweep_hi = np.maximum(hi[:2], hi[:2] + u[:2] * travel)
    olo, ohi = o["aabb"]
    c = (olo + ohi) / 2
    if ohi[2] > lo[2] or np.any(ohi[:2] < sweep_lo - 0.035) or np.any(olo[:2] > sweep_hi + 0.035):
        return None  # above the drawer's underside is the drawer's problem; clear already
    across = np.array([-u[1], u[0]])
    # slide it out sideways (across the slide direction) to the nearer side, clear of the drawer's edge
    lo_s, hi_s = min(sweep_lo @ np.abs(across), sweep_hi @ np.abs(across)), max(sweep_lo @ np.abs(across), sweep_hi @ np.abs(across))
    s = c[:2] @ np.abs(across)
    margin = max(0.045, 0.5 * float(np.abs(across) @ (ohi[:2] - olo[:2])) + 0.012)  # room to lift it out too
    target_s = lo_s - margin if s - lo_s < hi_s - s else hi_s + margin
    if abs(target_s - s) <= 0.10:
        return Nudge(obj, c[:2] + np.abs(across) * (target_s - s))
    # too far to either side (the object stands in front of the drawer's middle): push it straight out along
    # the opening direction, till its near side is past the open drawer's front
    corners = np.array([[x, y] for x in (olo[0], ohi[0]) for y in (olo[1], ohi[1])])
    front = max(float(lo[:2] @ u[:2]), float(hi[:2] @ u[:2])) + travel
    need = front + 0.015 - float(np.min(corners @ u[:2]))
    if 0.0 < need <= 0.08:
        return Nudge(obj, c[:2] + u[:2] * need)
    return None
