"""A CALVIN-compatible PyBullet world (spec §1-4), written from the spec, issuing upstream's call order.

``CalvinSim(scene="D", cameras=("static", "gripper"))`` builds the play table with the Panda
(``panda_longer_finger``), 240 Hz physics, 30 Hz control (8 substeps per step). It reproduces calvin_env
@797142c bit for bit with PyBullet 3.2.7 in DIRECT mode (TinyRenderer images); official datasets and
evaluations render with EGL, which is not pixel-identical (spec §4.3).

Episode independence (``fresh_physics=True``, the default): every reset after the first rebuilds the world
(``resetSimulation`` + the construction calls of spec §1, same client), so each episode starts exactly as the
official env's first reset in a fresh process: no contact caches, block velocities, button "was pressed"
flag or stored gripper action carried over from earlier episodes (spec §7.3). Body uids are unchanged.
``fresh_physics=False`` keeps one world for the whole process, as upstream's evaluation loop does; results then
depend on which episodes ran before in the same process (worker count, order, resume).

Public methods (the scripted expert may use all of them):
  reset(robot_obs=None, scene_obs=None) -> obs dict   official reset (scene, robot, one physics step)
  step(action) -> obs dict                            7-d relative array; (pos, orn, gripper) absolute
                                                      tuple; or {"type": cartesian_rel|cartesian_abs|
                                                      joint_rel|joint_abs, "action": ...}
  get_obs(), robot_obs(), scene_obs(), get_info()     upstream observation and info dicts
  render(camera) -> (rgb uint8 HxWx3, depth float32)
  tcp_pose() -> (pos (3,), quat xyzw (4,))            measured TCP (link 15)
  target_pose() -> (pos (3,), euler (3,))             the relative-action target (never re-synced)
  link_pose(name) / link_aabb(name)                   table links: button_link, switch_link, slide_link,
                                                      drawer_link, led_link, light_link, plank_link, base_link
  privileged() -> dict                                robot/scene obs, info, link poses/AABBs, block
                                                      poses/AABBs, joint states and limits, uids
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pybullet as pb
import yaml
from pybullet_utils.bullet_client import BulletClient

from vla_bench.types import VlaBenchError

SCENES = ("A", "B", "C", "D")
CAMERAS = ("static", "gripper")
GLOBAL_SCALING = 0.8
ACTION_REPEAT = int(240 // 30)  # 8 physics substeps per 30 Hz control step
# Robot constants (conf/robot/panda.yaml overlaid by panda_longer_finger.yaml, spec §3.1)
ARM_JOINTS = tuple(range(7))
GRIPPER_JOINTS = (9, 11)
TCP_LINK = 15
GRIPPER_CAM_LINK = 14
MAX_FORCE = 200.0
GRIPPER_FORCE = 200
MAX_VELOCITY = 2
LOWER_LIMITS = np.array([-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973])
UPPER_LIMITS = np.array([2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973])
MAX_REL_POS, MAX_REL_ORN = 0.02, 0.05
OFF_COLOR = (1, 1, 1, 1)
RENDERERS = ("tiny", "egl")  # tiny = TinyRenderer (CPU, plain DIRECT); egl = upstream's default plugin


def _load_yaml(path: Path) -> dict:
    return yaml.safe_load(path.read_text())


class _Camera:
    def __init__(self, cfg: dict, size: int | None):
        self.name = cfg["name"]
        self.width = size or cfg["width"]
        self.height = size or cfg["height"]
        self.fov, self.aspect = cfg["fov"], cfg["aspect"]
        self.near, self.far = cfg["nearval"], cfg["farval"]
        self.cfg = cfg

    def depth(self, z: np.ndarray) -> np.ndarray:
        return (self.far * self.near / (self.far - (self.far - self.near) * z)).astype(np.float32)


class CalvinSim:
    def __init__(self, scene: str = "D", cameras=CAMERAS, image_size: int | None = None, root: Path | None = None,
                 renderer: str = "tiny", fresh_physics: bool = True):
        if renderer not in RENDERERS:
            raise VlaBenchError(f"unknown CALVIN renderer {renderer!r}; choose one of {', '.join(RENDERERS)}")
        self.renderer = renderer
        if scene not in SCENES:
            raise VlaBenchError(f"unknown CALVIN scene {scene!r}; choose one of {', '.join(SCENES)}")
        bad = [c for c in cameras if c not in CAMERAS]
        if bad:
            raise VlaBenchError(f"unknown CALVIN camera(s) {bad}; available: {', '.join(CAMERAS)}")
        if root is None:
            from vla_bench.suites.calvin.assets import calvin_root

            root = calvin_root()
        self.root, self.data = Path(root), Path(root) / "data"
        self.scene_name = scene
        self.scene_cfg = _load_yaml(self.root / "conf" / "scene" / f"calvin_scene_{scene}.yaml")
        self.cameras = tuple(cameras)
        cam_dir = self.root / "conf" / "cameras" / "cameras"
        self._cams = {c: _Camera(_load_yaml(cam_dir / f"{c}.yaml"), image_size) for c in self.cameras}
        self.fresh_physics = bool(fresh_physics)
        self._used = False  # the world has been stepped since it was built
        self._build()

    # ---------------------------------------------------------------- construction (spec §1, §2.2, §3.3)
    def _build(self) -> None:
        if self.renderer == "egl":
            # As upstream: DIRECT with the largest camera size, then the EGL plugin (spec §1, §4.3).
            self.p = BulletClient(connection_mode=pb.DIRECT, options="--width=200 --height=200")
            self._load_egl()
        else:
            self.p = BulletClient(connection_mode=pb.DIRECT)
        self._build_world()
        if self.renderer == "egl":
            # The EGL plugin's first image in a client differs from every later one of the same state (measured:
            # ~20% of pixels, shading). One throwaway frame per camera makes every episode's first frame, the
            # first episode's included, the steady image a rebuilt world gives (TinyRenderer has no such effect).
            for c in self.cameras:
                self.render(c)

    def _build_world(self) -> None:
        """Spec §1 steps 2-7 on the connected client. Called again by a fresh-physics reset: resetSimulation
        drops every body, constraint, contact manifold and broadphase pair, and the identical reload then gives
        bit-for-bit the world of a new client (measured; restoreState of a construction snapshot is not exact)."""
        p = self.p
        p.resetSimulation()
        p.setPhysicsEngineParameter(deterministicOverlappingPairs=1)
        p.setTimeStep(1.0 / 240.0)
        p.resetSimulation()
        p.setGravity(0, 0, -9.8)
        p.setAdditionalSearchPath(str(self.data))
        self._load_robot()
        self._load_scene()
        static = self._cams.get("static")
        if static is not None:
            c = static.cfg
            self._static_view = p.computeViewMatrix(cameraEyePosition=c["look_from"],
                                                    cameraTargetPosition=c["look_at"],
                                                    cameraUpVector=c["up_vector"])
        self._proj = {n: p.computeProjectionMatrixFOV(fov=c.fov, aspect=c.aspect, nearVal=c.near, farVal=c.far)
                      for n, c in self._cams.items()}

    def _load_egl(self) -> None:
        import importlib.util

        egl = importlib.util.find_spec("eglRenderer")
        plugin = self.p.loadPlugin(egl.origin, "_eglRendererPlugin") if egl and egl.origin else -1
        if plugin < 0:
            self.p.disconnect()
            raise VlaBenchError("CALVIN renderer 'egl': PyBullet's eglRenderer plugin could not be loaded "
                                "(needs libEGL, e.g. apt-get install libegl1); use renderer='tiny'")

    def _load_robot(self) -> None:
        p, sc = self.p, self.scene_cfg
        base_pos, base_orn = sc["robot_base_position"], sc["robot_base_orientation"]
        self.initial_joints = list(sc["robot_initial_joint_positions"])
        # Without cameras the robot's visual meshes are never used: skipping them saves ~40 ms of the ~100 ms
        # world build and leaves physics bit-identical (collision shapes and inertia are unchanged; tested).
        flags = 0 if self.cameras else pb.URDF_IGNORE_VISUAL_SHAPES
        self.robot = p.loadURDF(str(self.data / "franka_panda" / "panda_longer_finger.urdf"), base_pos,
                                p.getQuaternionFromEuler(base_orn), useFixedBase=True, flags=flags)
        yaw = base_orn[2]
        vis = p.createVisualShape(pb.GEOM_CYLINDER, radius=0.13, length=base_pos[2], rgbaColor=[1, 1, 1, 1],
                                  visualFramePosition=[base_pos[0] - 0.05 * math.cos(yaw),
                                                       base_pos[1] - 0.05 * math.sin(yaw), base_pos[2] / 2])
        self.pedestal = p.createMultiBody(baseVisualShapeIndex=vis)
        c = p.createConstraint(self.robot, GRIPPER_JOINTS[0], self.robot, GRIPPER_JOINTS[1],
                               jointType=pb.JOINT_GEAR, jointAxis=[1, 0, 0],
                               parentFramePosition=[0, 0, 0], childFramePosition=[0, 0, 0])
        p.changeConstraint(c, gearRatio=-1, erp=0.1, maxForce=50)
        if p.getNumJoints(self.robot) != 16:
            raise VlaBenchError("franka_panda/panda_longer_finger.urdf is not the pinned CALVIN robot (16 joints)")
        self.ll, self.ul, self.jr = [-7] * 9, [7] * 9, [7] * 9
        self.rp = self.initial_joints + [0.04, 0.04]
        self.gripper_action = 1
        self._reset_robot(None)

    def _load_scene(self) -> None:
        p, objs = self.p, self.scene_cfg["objects"]
        self.block_names, self.blocks = [], {}
        surfaces = self.scene_cfg["surfaces"]
        for k, (name, cfg) in enumerate(objs["movable_objects"].items()):
            lo, hi = np.array(surfaces["table"][0]), np.array(surfaces["table"][1])
            pos = lo + (hi - lo) * np.array([(k + 0.5) / 3, 0.5, 0.0])  # placeholder pose, reset overrides it
            uid = p.loadURDF(str(self.data / cfg["file"]), pos.tolist(), [0, 0, 0, 1],
                             globalScaling=GLOBAL_SCALING)
            self.block_names.append(name)
            self.blocks[name] = uid
        tcfg = objs["fixed_objects"]["table"]
        self.table = p.loadURDF(str(self.data / tcfg["file"]), tcfg["initial_pos"],
                                p.getQuaternionFromEuler(tcfg["initial_orn"]), globalScaling=GLOBAL_SCALING)
        self.links = {"base_link": -1}
        self.joint_index, self.joint_limits = {}, {}
        for j in range(p.getNumJoints(self.table)):
            info = p.getJointInfo(self.table, j)
            self.joint_index[info[1].decode()] = j
            self.links[info[12].decode()] = j
            self.joint_limits[info[1].decode()] = (info[8], info[9])
        self.doors = list(tcfg["joints"])
        (self.button, bcfg), = tcfg["buttons"].items()
        (self.switch, scfg), = tcfg["switches"].items()
        self.button_effect, self.switch_effect = bcfg["effect"], scfg["effect"]
        self.lights = {name: (self.links[c["link"]], tuple(c["color"])) for name, c in tcfg["lights"].items()}
        self.light_state = {name: 0 for name in self.lights}
        for d in self.doors:
            p.setJointMotorControl2(self.table, self.joint_index[d], controlMode=pb.VELOCITY_CONTROL, force=4)
        p.setJointMotorControl2(self.table, self.joint_index[self.button], controlMode=pb.POSITION_CONTROL,
                                targetPosition=bcfg["initial_state"], force=4)
        p.setJointMotorControl2(self.table, self.joint_index[self.switch], controlMode=pb.VELOCITY_CONTROL, force=4)
        self.button_threshold = sum(self.joint_limits[self.button]) / 2
        self.switch_threshold = sum(self.joint_limits[self.switch]) / 2
        self.button_state, self.switch_state = 0, 0
        self._button_prev = False  # "was pressed at the previous update": set at construction, not by resets
        self.plane = p.loadURDF(str(self.data / "plane" / "plane.urdf"))
        self.surfaces = surfaces

    # ---------------------------------------------------------------- reset (spec §2.7, §3.4)
    def _reset_robot(self, robot_obs) -> None:
        p = self.p
        if robot_obs is None:
            q, w = self.initial_joints, 0.04
        else:
            q, w = list(robot_obs[7:14]), robot_obs[6] / 2
        for i in ARM_JOINTS:
            p.resetJointState(self.robot, i, q[i])
            p.setJointMotorControl2(self.robot, i, pb.POSITION_CONTROL, force=MAX_FORCE, targetPosition=q[i],
                                    maxVelocity=MAX_VELOCITY)
        for j in GRIPPER_JOINTS:
            p.resetJointState(self.robot, j, w)
            p.setJointMotorControl2(self.robot, j, pb.POSITION_CONTROL, force=GRIPPER_FORCE, targetPosition=w,
                                    maxVelocity=1)
        pos, orn = p.getLinkState(self.robot, TCP_LINK)[:2]
        self.target_pos = np.array(pos)
        self.target_orn = np.array(p.getEulerFromQuaternion(orn))

    def _set_light(self, name: str, on) -> None:
        link, color = self.lights[name]
        self.light_state[name] = 1 if on else 0
        self.p.changeVisualShape(self.table, link, rgbaColor=color if on else OFF_COLOR)

    def _reset_scene(self, scene_obs) -> None:
        p, t, ji = self.p, self.table, self.joint_index
        s = np.asarray(scene_obs, dtype=np.float64)
        for k, d in enumerate(self.doors):
            p.resetJointState(t, ji[d], s[k])
        for k, name in enumerate(self.lights):
            v = s[4 + k]
            if v not in (0, 1):
                raise VlaBenchError(f"scene_obs[{4 + k}] ({name}) must be 0 or 1, got {v}")
            self._set_light(name, v == 1)
        p.resetJointState(t, ji[self.button], s[2])
        self.button_state = self.light_state[self.button_effect]
        p.resetJointState(t, ji[self.switch], s[3])
        self.switch_state = 0
        for k, name in enumerate(self.block_names):
            o = 6 + 6 * k
            p.resetBasePositionAndOrientation(self.blocks[name], s[o:o + 3], p.getQuaternionFromEuler(s[o + 3:o + 6]))

    def _default_scene(self, rng: np.random.Generator) -> None:
        p, t, ji = self.p, self.table, self.joint_index
        for d in self.doors:
            p.resetJointState(t, ji[d], 0)
        p.resetJointState(t, ji[self.button], 0)
        p.resetJointState(t, ji[self.switch], 0)
        for name in self.lights:
            self._set_light(name, False)
        self.button_state = self.switch_state = 0
        names = list(self.surfaces)
        for _ in range(1000):
            for name in self.block_names:
                lo, hi = (np.array(b) for b in self.surfaces[names[rng.integers(len(names))]])
                pos = rng.uniform(lo, hi)
                orn = p.getQuaternionFromEuler([0, 0, rng.uniform(-math.pi, math.pi)])
                p.resetBasePositionAndOrientation(self.blocks[name], pos, orn)
            p.stepSimulation()
            uids = list(self.blocks.values())
            if not any(p.getContactPoints(bodyA=a, bodyB=b) for i, a in enumerate(uids) for b in uids[i + 1:]):
                return

    def reset(self, robot_obs=None, scene_obs=None, seed: int = 0, render: bool = True) -> dict:
        """Official reset: scene (from scene_obs, else random non-overlapping blocks), robot, 1 physics step.

        With ``fresh_physics`` a world that has been stepped is rebuilt first (see the module docstring)."""
        if self.fresh_physics and self._used:
            self._build_world()  # also restores the construction-time gripper action (+1) and button flag
        self._used = True  # the reset below steps the world
        if scene_obs is not None:
            self._reset_scene(scene_obs)
        else:
            self._default_scene(np.random.default_rng(seed))
        self._reset_robot(robot_obs)
        self.p.stepSimulation()
        return self.get_obs(render=render)

    # ---------------------------------------------------------------- actions (spec §3.6-3.8)
    def step(self, action, render: bool = True) -> dict:
        """One 30 Hz control step; returns the observation (images only if ``render``)."""
        self.apply_action(action)
        return self.step_physics(render)

    def step_physics(self, render: bool = True) -> dict:
        """The part of a step after the motor commands: 8 substeps, scene update, observation."""
        self._used = True
        for _ in range(ACTION_REPEAT):
            self.p.stepSimulation()
        self._update_scene()
        return self.get_obs(render=render)

    def apply_action(self, action) -> None:
        if isinstance(action, dict):
            kind, a = action.get("type"), action.get("action")
            if kind == "cartesian_rel":
                return self._cartesian_rel(np.asarray(a, dtype=np.float64))
            if kind == "cartesian_abs":
                if isinstance(a, tuple) and len(a) == 3:
                    return self._cartesian_abs(*a)
                a = np.asarray(a, dtype=np.float64)
                if a.shape == (7,):
                    return self._cartesian_abs(a[:3], a[3:6], a[6])
                if a.shape == (8,):
                    return self._cartesian_abs(a[:3], a[3:7], a[7])
            if kind in ("joint_rel", "joint_abs"):
                a = np.asarray(a, dtype=np.float64)
                if a.shape == (8,):
                    q = a[:7]
                    if kind == "joint_rel":
                        q = q + np.array([self.p.getJointState(self.robot, i)[0] for i in ARM_JOINTS])
                    self._motors(q, a[7])
                    return None
            raise VlaBenchError(f"bad CALVIN dict action {action!r}: type must be cartesian_rel (7 values), "
                                "cartesian_abs (3-tuple, 7 or 8 values), joint_rel or joint_abs (8 values)")
        if isinstance(action, tuple) and len(action) == 3:
            return self._cartesian_abs(*action)
        return self._cartesian_rel(np.asarray(action, dtype=np.float64))

    @staticmethod
    def _binary(g) -> int:
        # Upstream asserts +-1 and its policy wrapper binarises; we binarise the same way here.
        return 1 if float(g) > 0 else -1

    def _cartesian_rel(self, a: np.ndarray) -> None:
        if a.shape != (7,):
            raise VlaBenchError(f"CALVIN relative action must have 7 values, got shape {a.shape}")
        self.target_pos = self.target_pos + a[:3] * MAX_REL_POS * 1  # "magic" scaling factors are 1
        self.target_orn = self.target_orn + a[3:6] * MAX_REL_ORN * 1
        self._pose_command(self.target_pos, self.p.getQuaternionFromEuler(self.target_orn), a[6])

    def _cartesian_abs(self, pos, orn, gripper) -> None:
        orn = list(orn)
        if len(orn) == 3:
            orn = self.p.getQuaternionFromEuler(orn)
        self._pose_command(list(pos), orn, gripper)

    def _pose_command(self, pos, quat, gripper) -> None:
        q = self.p.calculateInverseKinematics(self.robot, TCP_LINK, pos, quat, self.ll, self.ul, self.jr, self.rp)
        self._motors(np.clip(np.array(q[:7]), LOWER_LIMITS, UPPER_LIMITS), gripper)

    def _motors(self, q, gripper) -> None:
        p = self.p
        self.gripper_action = self._binary(gripper)
        for i in ARM_JOINTS:
            p.setJointMotorControl2(self.robot, i, pb.POSITION_CONTROL, force=MAX_FORCE, targetPosition=q[i],
                                    maxVelocity=MAX_VELOCITY)
        target, force = (0.04, GRIPPER_FORCE / 100) if self.gripper_action == 1 else (0.0, GRIPPER_FORCE)
        for j in GRIPPER_JOINTS:
            p.setJointMotorControl2(self.robot, j, pb.POSITION_CONTROL, targetPosition=target, force=force,
                                    maxVelocity=1)

    def _update_scene(self) -> None:
        """Button (latching toggle -> LED) then switch (level-following -> lightbulb), spec §2.5."""
        p, ji = self.p, self.joint_index
        pressed = p.getJointState(self.table, ji[self.button])[0] > self.button_threshold
        if pressed and not self._button_prev:
            self.button_state = 1 - self.button_state
            self._set_light(self.button_effect, self.button_state == 1)
        self._button_prev = pressed
        on = p.getJointState(self.table, ji[self.switch])[0] > self.switch_threshold
        if on:
            if self.switch_state == 0:
                self._set_light(self.switch_effect, True)
            self.switch_state = 1
        else:
            if self.switch_state == 1:
                self._set_light(self.switch_effect, False)
            self.switch_state = 0

    # ---------------------------------------------------------------- observations (spec §2.7, §3.5, §4)
    def robot_obs(self) -> np.ndarray:
        p = self.p
        pos, orn = p.getLinkState(self.robot, TCP_LINK)[:2]
        width = p.getJointState(self.robot, GRIPPER_JOINTS[0])[0] + p.getJointState(self.robot, GRIPPER_JOINTS[1])[0]
        arm = [p.getJointState(self.robot, i)[0] for i in ARM_JOINTS]
        return np.array([*pos, *p.getEulerFromQuaternion(orn), width, *arm, self.gripper_action], dtype=np.float64)

    def scene_obs(self) -> np.ndarray:
        p, t, ji = self.p, self.table, self.joint_index
        vals = [p.getJointState(t, ji[d])[0] for d in self.doors]
        vals += [p.getJointState(t, ji[self.button])[0], p.getJointState(t, ji[self.switch])[0]]
        vals += [self.light_state[n] for n in self.lights]
        for name in self.block_names:
            pos, orn = p.getBasePositionAndOrientation(self.blocks[name])
            vals += [*pos, *p.getEulerFromQuaternion(orn)]
        return np.array(vals, dtype=np.float64)

    def render(self, camera: str) -> tuple[np.ndarray, np.ndarray]:
        p, cam = self.p, self._cams[camera]
        if camera == "static":
            view = self._static_view
        else:
            pos, orn = p.getLinkState(self.robot, GRIPPER_CAM_LINK)[:2]
            rot = np.array(p.getMatrixFromQuaternion(orn)).reshape(3, 3)
            pos = np.array(pos)
            view = p.computeViewMatrix(pos, pos + rot[:, 1], -rot[:, 2])
        _, _, rgb, depth, _ = p.getCameraImage(cam.width, cam.height, viewMatrix=view,
                                               projectionMatrix=self._proj[camera])
        rgb = np.asarray(rgb, dtype=np.uint8).reshape(cam.height, cam.width, 4)[:, :, :3]
        depth = np.asarray(depth, dtype=np.float32).reshape(cam.height, cam.width)
        return np.ascontiguousarray(rgb), cam.depth(depth)

    def get_obs(self, render: bool = True) -> dict:
        rgb, depth = {}, {}
        if render:
            for c in self.cameras:
                rgb[f"rgb_{c}"], depth[f"depth_{c}"] = self.render(c)
        return {"rgb_obs": rgb, "depth_obs": depth, "robot_obs": self.robot_obs(), "scene_obs": self.scene_obs()}

    def get_info(self) -> dict:
        """Upstream info dict (spec §5.1): robot_info and scene_info; what the oracle reads."""
        p, t, ji = self.p, self.table, self.joint_index
        pos, orn = p.getLinkState(self.robot, TCP_LINK)[:2]
        robot_info = {
            "tcp_pos": pos, "tcp_orn": p.getEulerFromQuaternion(orn),
            "gripper_opening_width": p.getJointState(self.robot, 9)[0] + p.getJointState(self.robot, 11)[0],
            "arm_joint_states": [p.getJointState(self.robot, i)[0] for i in ARM_JOINTS],
            "gripper_action": self.gripper_action, "uid": self.robot,
            "contacts": p.getContactPoints(bodyA=self.robot),
        }
        movable = {}
        for name in self.block_names:
            uid = self.blocks[name]
            bpos, born = p.getBasePositionAndOrientation(uid)
            lin, ang = p.getBaseVelocity(uid)
            movable[name] = {"current_pos": bpos, "current_orn": born, "current_lin_vel": lin,
                             "current_ang_vel": ang, "contacts": p.getContactPoints(bodyA=uid), "uid": uid}
        scene_info = {
            "fixed_objects": {"table": {"uid": t, "links": dict(self.links),
                                        "contacts": p.getContactPoints(bodyA=t)}},
            "movable_objects": movable,
            "doors": {d: {"current_state": p.getJointState(t, ji[d])[0]} for d in self.doors},
            "buttons": {self.button: {"joint_state": p.getJointState(t, ji[self.button])[0],
                                      "logical_state": self.button_state}},
            "switches": {self.switch: {"joint_state": p.getJointState(t, ji[self.switch])[0],
                                       "logical_state": self.switch_state}},
            "lights": {n: {"logical_state": self.light_state[n]} for n in self.lights},
        }
        return {"robot_info": robot_info, "scene_info": scene_info}

    # ---------------------------------------------------------------- helpers for scripted experts
    def tcp_pose(self) -> tuple[np.ndarray, np.ndarray]:
        pos, orn = self.p.getLinkState(self.robot, TCP_LINK)[:2]
        return np.array(pos), np.array(orn)

    def target_pose(self) -> tuple[np.ndarray, np.ndarray]:
        return self.target_pos.copy(), self.target_orn.copy()

    def link_pose(self, link: str) -> tuple[np.ndarray, np.ndarray]:
        """World pose (link frame) of a table link; base_link gives the table's base pose."""
        if link not in self.links:
            raise VlaBenchError(f"unknown table link {link!r}; known: {', '.join(self.links)}")
        idx = self.links[link]
        if idx == -1:
            pos, orn = self.p.getBasePositionAndOrientation(self.table)
        else:
            pos, orn = self.p.getLinkState(self.table, idx)[4:6]
        return np.array(pos), np.array(orn)

    def link_aabb(self, link: str) -> tuple[np.ndarray, np.ndarray]:
        lo, hi = self.p.getAABB(self.table, self.links[link])
        return np.array(lo), np.array(hi)

    def privileged(self, info: dict | None = None) -> dict:
        p = self.p
        tcp_pos, tcp_quat = self.tcp_pose()
        blocks = {}
        for name in self.block_names:
            uid = self.blocks[name]
            pos, orn = p.getBasePositionAndOrientation(uid)
            lo, hi = p.getAABB(uid)
            blocks[name] = {"uid": uid, "pos": np.array(pos), "quat": np.array(orn),
                            "euler": np.array(p.getEulerFromQuaternion(orn)), "aabb": (np.array(lo), np.array(hi))}
        links = {}
        for name in self.links:
            pos, orn = self.link_pose(name)
            links[name] = {"index": self.links[name], "pos": pos, "quat": orn, "aabb": self.link_aabb(name)}
        joints = {n: {"index": self.joint_index[n], "state": p.getJointState(self.table, self.joint_index[n])[0],
                      "limits": self.joint_limits[n]} for n in [*self.doors, self.button, self.switch]}
        return {
            "robot_obs": self.robot_obs(), "scene_obs": self.scene_obs(),
            "info": info if info is not None else self.get_info(),
            "tcp_pos": tcp_pos, "tcp_quat": tcp_quat, "tcp_euler": np.array(p.getEulerFromQuaternion(tcp_quat)),
            "target_pos": self.target_pos.copy(), "target_euler": self.target_orn.copy(),
            "gripper_width": float(self.robot_obs()[6]), "gripper_action": self.gripper_action,
            "blocks": blocks, "table_links": links, "table_joints": joints,
            "uids": {"robot": self.robot, "table": self.table, "plane": self.plane, **self.blocks},
            "thresholds": {"button": self.button_threshold, "switch": self.switch_threshold},
            "scene": self.scene_name,
        }

    def close(self) -> None:
        try:
            self.p.disconnect()
        except pb.error:
            pass
