"""Affordance skills from RGB-D (paper Sections 3.2 and 4.2): transferred part regions -> actions.

>>> cam = Camera(fx=525, fy=525, cx=320, cy=240, depth_scale=0.001, pose=T_world_cam)
>>> g = grasp_pose(result.masks["grasp"], depth_raw, cam)      # Grasp: position, axis_yaw, width
>>> c = contain_point(result.masks["contain"], depth_raw, cam)  # Contain: position

Multi-object scenes (instances, distractor rejection, order) are in :mod:`affcorrs.scenes` (above skills and memory).
"""

from __future__ import annotations

from ..errors import SkillError
from .camera import Camera, load_camera, load_depth_m
from .contain import Contain, contain_point
from .grasp import Grasp, grasp_pose
from .points import SkillConfig, part_points
from .registry import DEFAULT_BINDINGS, SKILLS, bind, register, run_skill

__all__ = [
    "Camera",
    "Contain",
    "DEFAULT_BINDINGS",
    "Grasp",
    "SKILLS",
    "SkillConfig",
    "SkillError",
    "bind",
    "contain_point",
    "grasp_pose",
    "load_camera",
    "load_depth_m",
    "part_points",
    "register",
    "run_skill",
]
