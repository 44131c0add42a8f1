"""A privileged scripted expert for LIBERO, through the 7-d OSC delta interface.

It reads object, fixture, region and joint state from ``Observation.privileged`` and the hand pose from
``Observation.state``. At the first step it turns the task's BDDL goal (the conjunction LIBERO's own success
check evaluates) into an ordered list of skills from ``motions.py``, one per predicate:

* ``open`` / ``close`` of a drawer region -> ``PullHandle`` / ``PushHandle`` on the region's slide joint;
* ``open`` / ``close`` of a hinged door (a microwave) -> ``PullDoor`` (by its handle bar) / ``PushDoor``;
* ``turnon`` / ``turnoff`` of a stove -> ``TurnKnob`` on its knob joint;
* ``on`` / ``in`` -> ``PickPlace``; ``on(x, region)`` of a table region for a flat object too wide to
  grasp (a plate) -> ``PushObject``; ``in(x, drawer_region)`` with the drawer shut first opens it;
  ``in(x, a roofed region lower than x stands)`` (a book under a shelf's bottom board) -> ``LayIn``.

Order: switch and open first, then the placements, then the closings (put the bowl in the drawer, then
shut it); a drawer that nothing goes into is shut first (it may hang over the object to pick). Each skill runs until its own predicate holds (``privileged["goal_holds"]``) or it gives up; a
later skill never undoes an earlier one on purpose. Goals it has no skill for are
refused at the first ``act`` with ``on_unsupported="error"``, or held still with ``"hold"``: ``in`` a
region under its fixture's roof goes in sideways through the one open side (a shelf's layer, an open
microwave; ``PickPlace._entry``); ``in`` a shut microwave is refused.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from vla_bench.policy import BasePolicy
from vla_bench.suites.libero import motions as M
from vla_bench.types import ActionSpec, EpisodeSpec, Observation, VlaBenchError

FLAT = 0.03  # objects lower than this and wider than the gripper are pushed, not picked


def plan_for(goal: list[list[str]], p: dict, preclose: bool = False) -> list[M.Skill] | None:
    """Skills for the goal conjunction, in the order they will run; None if a predicate has no skill."""
    first, middle, last = [], [], []
    for i, pred in enumerate(goal):
        kind = pred[0].lower()
        if kind in ("open", "close") and len(pred) == 2:
            joint = M.joint_of_region(p, pred[1])
            art = p["articulations"].get(joint) if joint else None
            if art is not None and art["type"] == "hinge" and not art.get("turnon_ranges"):  # a door (microwave)
                if kind == "close":
                    last.append(M.PushDoor(i, joint))  # push it round to shut
                elif "out_dir" in art:
                    first.append(M.PullDoor(i, joint))  # pull it open by its handle bar
                else:
                    return None
                continue
            if art is None or art["type"] != "slide":
                return None
            (first if kind == "open" else last).append(
                M.PullHandle(i, joint) if kind == "open" else M.PushHandle(i, joint))
        elif kind in ("turnon", "turnoff") and len(pred) == 2:
            joint = M.joint_of_region(p, pred[1])
            art = p["articulations"].get(joint) if joint else None
            if art is None or art["type"] != "hinge" or not art.get("turnon_ranges"):
                return None
            first.append(M.TurnKnob(i, joint, kind))
        elif kind in ("on", "in") and len(pred) == 3:
            _, obj, dest = pred
            if obj not in p["objects"] or (dest not in p["objects"] and dest not in p["sites"]):
                return None
            o = p["objects"][obj]
            ext = o["local_aabb"][1] - o["local_aabb"][0]
            site = p["sites"].get(dest)
            if kind == "in" and site is not None and site.get("side_entry") is None and any(
                    a["owner"] == site.get("parent") and a["type"] == "hinge" and not a.get("turnon_ranges")
                    for a in p["articulations"].values()):
                return None  # into a shut microwave (or one whose opening was not found): not done
            if kind == "on" and site is not None and not site.get("parent") and ext[2] < FLAT \
                    and min(ext[0], ext[1]) > M.MAX_OPENING:
                middle.append(M.PushObject(i, obj, dest))
                continue
            joint = M.joint_of_region(p, dest) if site is not None and site.get("joints") else None
            if kind == "in" and joint and not M.joint_state_holds(p["articulations"][joint], "open"):
                nudge = M.clear_drawer_sweep(p, joint, obj)  # the drawer would open over the object
                pull = next((s for s in first if isinstance(s, M.PullHandle) and s.joint == joint), None)
                if pull is None:
                    first.extend(([nudge] if nudge else []) + [M.PullHandle(None, joint)])
                elif nudge:  # an explicit "open the drawer" of the goal: clear its sweep before it runs
                    first.insert(first.index(pull), nudge)
            if kind == "in" and M.lays_in(p, obj, dest):
                middle.append(M.LayIn(i, obj, dest))  # lay it down first: too tall to go in standing
                continue
            middle.append(M.PickPlace(i, obj, dest, kind, preclose=preclose))
            middle[-1].plan_topple(p)
        else:
            return None
    # the base of a stack goes to its place before anything is stacked onto it ("stack the right bowl on the
    # left bowl and place them in the tray": the left bowl into the tray first)
    for s in [s for s in middle if isinstance(s, M.PickPlace)]:
        base = next((t for t in middle if isinstance(t, M.PickPlace) and t.obj == s.dest), None)
        if base is not None and middle.index(base) > middle.index(s):
            middle.remove(base)
            middle.insert(middle.index(s), base)
    # several objects onto one small region (two moka pots on a burner): side by side, not on top of each other
    shared: dict[str, list[M.PickPlace]] = {}
    for s in middle:
        if isinstance(s, M.PickPlace) and s.dest in p["sites"]:
            shared.setdefault(s.dest, []).append(s)
    for dest, group in shared.items():
        half = p["sites"][dest]["size"]
        if len(group) > 1 and max(half[0], half[1]) < 0.1:
            ext = np.max([p["objects"][s.obj]["aabb"][1] - p["objects"][s.obj]["aabb"][0] for s in group], axis=0)
            k = int(np.argmin(ext[:2]))  # side by side along the objects' narrow direction
            step = min(float(ext[k]) + 0.012, 1.2 * float(half[k]))
            for j, s in enumerate(group):
                off = [0.0, 0.0]
                off[k] = (j - (len(group) - 1) / 2) * step
                s.offset = np.array([off[0], off[1], 0.0])
    # a drawer that nothing goes into is shut before the placements, not after them: open, it may hang over
    # what is to be picked (KITCHEN_SCENE10's bowl stands half under the open top drawer)
    filled = {M.joint_of_region(p, s.dest) for s in middle
              if isinstance(s, M.PickPlace) and s.relation == "in" and p["sites"].get(s.dest, {}).get("joints")}
    early = [s for s in last if isinstance(s, M.PushHandle) and s.joint not in filled]
    last = [s for s in last if s not in early]
    return early + first + middle + last


class LiberoExpertPolicy(BasePolicy):
    """Scripted expert (``libero-expert``). ``on_unsupported``: "error" raises at the first step for a goal it
    cannot do; "hold" keeps the arm still (the episode then fails on its step limit)."""

    name = "libero-expert"
    privileged = True
    cameras: tuple[str, ...] | None = ()

    def __init__(self, gain: float = 2.0, on_unsupported: str = "error", preclose: bool = False):
        if on_unsupported not in ("error", "hold"):
            raise VlaBenchError(f"libero-expert: on_unsupported must be 'error' or 'hold', got {on_unsupported!r}")
        self.preclose = bool(preclose)
        self.gain = float(gain)
        self.on_unsupported = on_unsupported
        self.skills: list[M.Skill] | None = None

    def reset(self, episode: EpisodeSpec, action_spec: ActionSpec) -> None:
        super().reset(episode, action_spec)
        if action_spec.dim != 7:
            raise VlaBenchError(f"libero-expert drives LIBERO's 7-d OSC actions, got an action spec of dim {action_spec.dim}")
        self.skills = None  # per episode: new list and skill objects (the harness shares copies of this policy)
        self.current = 0
        self.holding_still = False

    @property
    def phase(self) -> str:
        if self.holding_still or not self.skills:
            return "hold" if self.holding_still else "start"
        if self.current >= len(self.skills):
            return "hold"
        s = self.skills[self.current]
        sub = getattr(s, "sub", None)
        return f"{s.name}{self.current}:{sub.name}:{sub.phase}" if sub is not None else f"{s.name}{self.current}:{s.phase}"

    def act(self, obs: Observation) -> np.ndarray:
        p = obs.privileged
        if p is None:
            raise VlaBenchError("libero-expert is privileged: build the env with EnvConfig(privileged=True)")
        if self.skills is None and not self.holding_still:
            self.skills = plan_for(p["goal"], p, preclose=self.preclose)
            if self.skills is None:
                if self.on_unsupported == "error":
                    raise VlaBenchError(f"libero-expert cannot do the goal {p['goal']} (task {self.episode.task})")
                self.holding_still = True
        still = np.array([0, 0, 0, 0, 0, 0, M.OPEN], dtype=np.float64)
        if self.holding_still:
            return still
        gap = float(obs.state["robot0_gripper_qpos"][0] - obs.state["robot0_gripper_qpos"][1])
        eef = np.asarray(obs.state["robot0_eef_pos"], dtype=np.float64)
        rot = Rotation.from_quat(obs.state["robot0_eef_quat"]).as_matrix()
        ctx = M.Ctx(p, eef, rot, gap, self.gain, q=obs.state.get("robot0_joint_pos"))
        while self.current < len(self.skills):
            action = self.skills[self.current].step(ctx)
            if action is not None:
                return action
            self.current += 1
        # everything ran: if a predicate came undone, run its skill again (once each, at most MAX_ATTEMPTS)
        for i, s in enumerate(self.skills):
            if not s.holds(p) and s.attempts < M.MAX_ATTEMPTS:
                s.attempts += 1
                s.restart()
                self.current = i
                return still
        return still
