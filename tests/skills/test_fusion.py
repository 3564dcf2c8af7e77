"""Several views fused in 3D: visibility, the vote, occlusion, one view's cloud, bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest

from affcorrs.camera import Camera
from affcorrs.errors import ConfigError, InputError
from affcorrs.skills import grasp_pose
from affcorrs.skills.fusion import FusionConfig, Plane, ViewLabels, fuse_views
from helpers.synth import look_at, render_box

H, W = 120, 160
BOX = {"centre": (0.01, -0.02), "yaw": 0.4, "size": (0.10, 0.03, 0.03)}
TABLE = Plane(np.array([0.0, 0.0, 1.0]), 0.0, 0.004)


def _view(yaw_deg: float, accept: bool = True, occlude: bool = False, name: str = "view") -> ViewLabels:
    cam = Camera(300, 300, (W - 1) / 2, (H - 1) / 2, 1.0, look_at(0.5, 30.0, yaw_deg))
    box, mask, _ = render_box(cam, H, W, **BOX)
    inst = np.where(mask, 0, -1).astype(np.int32)
    if occlude:  # something 0.2 m in front of the camera hides the box: a second instance, nearer
        box = np.where(mask, 0.2, box)
        inst = np.where(mask, 1, -1).astype(np.int32)
        mask = np.zeros_like(mask)
    score = (mask & accept).astype(np.float32)
    return ViewLabels(box, cam, inst, {"grasp": score}, name)


def _box_object(cloud):
    """The fused object whose voxels lie around the box (not the occluder)."""
    c = np.array([*BOX["centre"], 0.015])
    return min(cloud.objects, key=lambda o: np.linalg.norm(cloud.points[o.voxels].mean(0) - c))


def test_views_of_one_box_fuse_into_one_object_with_its_grasp():
    cloud = fuse_views([_view(0), _view(120), _view(240)], {"grasp": "grasp"}, TABLE)
    assert len(cloud.objects) == 1
    o = cloud.objects[0]
    assert o.accepted["grasp"] and o.order == 1 and o.votes["grasp"] == 1.0
    g = o.skills["grasp"]
    assert np.allclose(g["position"][:2], BOX["centre"], atol=0.004)
    assert abs(math.remainder(g["axis_yaw"] - BOX["yaw"], math.pi)) < 0.1
    assert g["width"] == pytest.approx(0.03, abs=0.008)
    assert (cloud.seen[o.voxels] >= 2).mean() > 0.5  # most of the box is seen by several views


def test_an_occluded_view_does_not_vote_where_it_does_not_see():
    occluded = _view(0, occlude=True)
    alone = fuse_views([occluded], {"grasp": "grasp"}, TABLE)
    assert not any(o.accepted["grasp"] for o in alone.objects)
    cloud = fuse_views([occluded, _view(120), _view(240)], {"grasp": "grasp"}, TABLE)
    o = _box_object(cloud)
    assert o.accepted["grasp"] and (0, 1) not in o.members
    assert np.allclose(o.skills["grasp"]["position"][:2], BOX["centre"], atol=0.004)
    # the hidden view left out: only at the box's foot does it see (the table) and vote against
    assert (cloud.scores["grasp"][o.parts["grasp"]] == 1.0).mean() > 0.9


def test_a_distractor_accepted_by_one_view_of_three_is_outvoted():
    cloud = fuse_views([_view(0), _view(120, accept=False), _view(240, accept=False)], {"grasp": "grasp"}, TABLE)
    (o,) = cloud.objects
    assert not o.accepted["grasp"] and 0.2 < o.votes["grasp"] < 0.5  # weighted by what each view sees
    assert "1 of the 3 views" in o.reason["grasp"] and "grasp" not in o.skills


def test_a_view_in_which_the_part_is_hidden_abstains_from_the_object_vote():
    occluded = _view(0, occlude=True)  # its instance 1 is the occluder; it has no part anywhere
    cloud = fuse_views([occluded, _view(120), _view(240, accept=False)], {"grasp": "grasp"}, TABLE)
    o = _box_object(cloud)
    assert o.votes["grasp"] == pytest.approx(0.5, abs=0.1) and o.accepted["grasp"]


def test_one_views_cloud_is_its_mask_on_the_voxel_grid():
    v = _view(0)
    cloud = fuse_views([v], {"grasp": "grasp"}, None, FusionConfig(voxel_m=0.002))
    o = cloud.objects[0]
    assert set(np.unique(cloud.scores["grasp"])) <= {0.0, 1.0} and (cloud.seen == 1).all()
    direct = grasp_pose(v.scores["grasp"] > 0, v.depth_m, v.camera)
    assert np.allclose(o.skills["grasp"]["position"], direct.position, atol=0.002)
    px, vox = cloud.view_points[0]
    assert len(px) == int((v.instances >= 0).sum()) and vox.max() < len(cloud.points)


def test_bad_views_and_settings_are_refused():
    v = _view(0)
    with pytest.raises(InputError, match="instances"):
        ViewLabels(v.depth_m, v.camera, v.instances[:, :10], v.scores)
    with pytest.raises(InputError, match="no scores for part"):
        fuse_views([v], {"contain": "contain"})
    with pytest.raises(InputError, match="no view"):
        fuse_views([], {"grasp": "grasp"})
    with pytest.raises(ConfigError, match="voxel_m"):
        FusionConfig(voxel_m=0.0)
    with pytest.raises(ConfigError, match="min_score"):
        FusionConfig(min_score=1.5)
