"""The Franka Panda of ``pybullet_data`` (``franka_panda/panda.urdf``): IK, arm and gripper control.

The tool centre point (TCP) is ``panda_grasptarget`` (link 11), between the fingertips.  A top
grasp at yaw ``psi`` is the orientation ``rpy = (pi, 0, psi)``: the hand points down and its
fingers move along world ``(cos(psi - pi/2), sin(psi - pi/2))``, i.e. they close across an axis
of direction ``psi`` (``affcorrs.skills.Grasp.axis_yaw``).

Free-space moves (from the parked pose to the pre-grasp pose above the object, and back) are
kinematic (joint reset to the IK solution); every motion near the objects (descend, close,
lift, release) is simulated with position-controlled joints and contacts.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

__all__ = ["Panda"]

ARM = list(range(7))
FINGERS = [9, 10]
TCP = 11
_LL = [-2.9671, -1.8326, -2.9671, -3.0718, -2.9671, -0.0175, -2.9671]
_UL = [2.9671, 1.8326, 2.9671, -0.0698, 2.9671, 3.7525, 2.9671]
_REST = [0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785]
#: parked out of the camera's view (the arm turned to the robot's right side, folded)
PARK = [-1.5708, -0.6, 0.0, -2.6, 0.0, 2.0, 0.785]
_FORCES = [87.0] * 4 + [12.0] * 3


class Panda:
    """A fixed-base Panda at ``base`` (world), the table top at z = 0."""

    def __init__(self, cid: int, base=(0.0, 0.0, 0.0)) -> None:
        import pybullet as p  # pybullet: optional (the sim extra)
        import pybullet_data  # ... and its data files (the Panda, the plane)

        self.p, self.cid = p, cid
        p.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=cid)
        self.body = p.loadURDF(
            "franka_panda/panda.urdf",
            list(base),
            useFixedBase=True,
            flags=p.URDF_USE_SELF_COLLISION_EXCLUDE_PARENT,
            physicsClientId=cid,
        )
        for j in FINGERS:
            p.changeDynamics(self.body, j, lateralFriction=1.6, spinningFriction=0.01, physicsClientId=cid)
        self.monitor: Callable[[], None] | None = None
        self.park()

    # ------------------------------------------------------------------ kinematics
    def _orn(self, yaw: float):
        return self.p.getQuaternionFromEuler((math.pi, 0.0, yaw))

    def ik(self, pos, yaw: float) -> list[float]:
        p = self.p
        q = p.calculateInverseKinematics(
            self.body,
            TCP,
            list(pos),
            self._orn(yaw),
            lowerLimits=_LL,
            upperLimits=_UL,
            jointRanges=[u - l for l, u in zip(_LL, _UL)],
            restPoses=_REST,
            maxNumIterations=200,
            residualThreshold=1e-5,
            physicsClientId=self.cid,
        )
        return list(q[:7])

    def tcp(self) -> np.ndarray:
        return np.array(self.p.getLinkState(self.body, TCP, computeForwardKinematics=True, physicsClientId=self.cid)[4])

    def finger_positions(self) -> np.ndarray:
        return np.array(
            [
                self.p.getLinkState(self.body, j, computeForwardKinematics=True, physicsClientId=self.cid)[4]
                for j in FINGERS
            ]
        )

    def set_joints(self, q, fingers: float | None = None) -> None:
        """Kinematic: reset the arm (and fingers, per-finger opening in metres) and hold them there."""
        p = self.p
        for j, v in zip(ARM, q):
            p.resetJointState(self.body, j, v, physicsClientId=self.cid)
        if fingers is not None:
            for j in FINGERS:
                p.resetJointState(self.body, j, fingers, physicsClientId=self.cid)
        self._command(q, fingers)

    def _command(self, q, fingers: float | None, finger_force: float = 40.0) -> None:
        p = self.p
        self._q = list(q)
        p.setJointMotorControlArray(
            self.body, ARM, p.POSITION_CONTROL, targetPositions=list(q), forces=_FORCES, physicsClientId=self.cid
        )
        if fingers is not None:
            p.setJointMotorControlArray(
                self.body,
                FINGERS,
                p.POSITION_CONTROL,
                targetPositions=[fingers] * 2,
                forces=[finger_force] * 2,
                physicsClientId=self.cid,
            )

    def park(self) -> None:
        self.set_joints(PARK, 0.04)
        self._fingers = 0.04

    def teleport(self, pos, yaw: float, fingers: float = 0.04) -> float:
        """Kinematic move of the TCP to ``pos`` (top grasp orientation ``yaw``); returns the TCP error (m)."""
        for _ in range(4):
            self.set_joints(self.ik(pos, yaw), fingers)
        self._fingers = fingers
        return float(np.linalg.norm(self.tcp() - np.asarray(pos)))

    # ------------------------------------------------------------------ simulated motion
    def step(self, n: int) -> None:
        for _ in range(n):
            self.p.stepSimulation(physicsClientId=self.cid)
            if self.monitor is not None:
                self.monitor()

    def move_linear(self, start, end, yaw: float, speed: float = 0.25, substeps: int = 4) -> float:
        """Simulated straight-line TCP move at ``speed`` m/s (waypoints every ``substeps`` steps)."""
        start, end = np.asarray(start, float), np.asarray(end, float)
        dist = float(np.linalg.norm(end - start))
        n = max(1, int(math.ceil(dist / (speed * substeps / 240))))
        for k in range(1, n + 1):
            self._command(self.ik(start + (end - start) * k / n, yaw), self._fingers, self._finger_force)
            self.step(substeps)
        self.step(20)
        return float(np.linalg.norm(self.tcp() - end))

    _finger_force = 40.0

    def gripper(self, opening: float, steps: int = 80, force: float = 40.0) -> None:
        """Simulated: drive each finger to ``opening`` metres (0 = closed, 0.04 = open) with ``force`` N."""
        self._fingers, self._finger_force = float(opening), float(force)
        self._command(self._q, self._fingers, force)
        self.step(steps)

    def finger_opening(self) -> float:
        return float(sum(self.p.getJointState(self.body, j, physicsClientId=self.cid)[0] for j in FINGERS))
