"""Affordance skills from RGB-D (paper Sections 3.2 and 4.2): transferred part regions -> actions.

>>> cam = Camera(fx=525, fy=525, cx=320, cy=240, depth_scale=0.001, pose=T_world_cam)
>>> depth_m = load_depth("depth.png", image.shape[:2], depth_scale=cam.depth_scale)  # metres, once
>>> g = grasp_pose(result.masks["grasp"], depth_m, cam)      # Grasp: position, axis_yaw, width, pose
>>> c = contain_point(result.masks["contain"], depth_m, cam)  # Contain: position, pose
>>> g.pose.to_dict()  # frame_id, position, orientation (x, y, z, w), approach, opening

Every skill takes depth in metres (:func:`affcorrs.inputs.load_depth` applies the camera's
``depth_scale`` to an integer depth image, once).  The camera is :mod:`affcorrs.camera`; the
skills' names and the part -> skill binding are :mod:`affcorrs.skillnames`; every skill's
output carries a 6-DoF :class:`~affcorrs.skills.pose.Pose` (:mod:`affcorrs.skills.pose`).

Multi-object scenes (instances, distractor rejection, order) are in :mod:`affcorrs.scenes` (above skills and memory).
"""

from __future__ import annotations

from ..errors import SkillError
from .contain import Contain, contain_point
from .grasp import Grasp, grasp_pose
from .points import SkillConfig, part_points
from .pose import Pose, matrix_from_quat, quat_from_matrix, up_vector
from .registry import DEFAULT_BINDINGS, SKILLS, bind, register, run_skill, unregister

__all__ = [
    "Contain",
    "DEFAULT_BINDINGS",
    "Grasp",
    "Pose",
    "SKILLS",
    "SkillConfig",
    "SkillError",
    "bind",
    "contain_point",
    "grasp_pose",
    "matrix_from_quat",
    "part_points",
    "quat_from_matrix",
    "register",
    "run_skill",
    "unregister",
    "up_vector",
]
