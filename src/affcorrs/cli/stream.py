"""``affcorrs stream``: an RGB-D ROS 2 bag through ``affcorrs skill``'s scene step, frame by frame,
into a new bag of part masks, part clouds and skill poses (:mod:`affcorrs.stream`)."""

from __future__ import annotations

import argparse
import logging

from ..errors import InputError
from ..memory import AUTO
from ..provenance import __version__
from ..stream import StreamSettings, Topics, index_bag, stream_bag
from .args import part_pair
from .library import add_library_arg
from .skill import add_scene_options, load_support_inputs, plan_scene, prepare_scene_run

log = logging.getLogger(__name__)

_D = StreamSettings()


def add_stream_parser(sub: argparse._SubParsersAction) -> None:
    """Register ``affcorrs stream``."""
    p = sub.add_parser(
        "stream",
        help="run the parts' skills on every frame of an RGB-D ROS 2 bag; write masks, clouds and poses to a bag",
        description="Read a rosbag2 folder (sqlite3 or MCAP; no ROS install needed), pair each colour frame "
        "with the nearest depth frame, run the scene step of `affcorrs skill` on every (--every N-th) "
        "frame and write OUT, a rosbag2 with per frame and part a mono8 mask Image, a PointCloud2 of "
        "the part's points (x y z part object score) and a PoseStamped per skill, on topics named "
        "after the parts (PREFIX/<part>/mask, points, pose; PREFIX/skills: the frame's skills.json "
        "objects as std_msgs/String). A killed run resumes from OUT.partial.",
    )
    p.add_argument("--bag", required=True, metavar="IN", help="input rosbag2 folder (or its .db3 / .mcap file)")
    p.add_argument("--image-topic", required=True, metavar="T", help="colour sensor_msgs/Image topic (rgb8, bgr8)")
    p.add_argument(
        "--depth-topic",
        required=True,
        metavar="D",
        help="depth sensor_msgs/Image topic registered to colour (16UC1 millimetres or 32FC1 metres)",
    )
    p.add_argument(
        "--camera-info-topic", required=True, metavar="C", help="sensor_msgs/CameraInfo of the colour camera"
    )
    p.add_argument(
        "--support",
        dest="support_name",
        required=True,
        metavar="NAME|auto",
        help="a library support (its masks, depth and skill bindings), or auto: the library as a memory",
    )
    p.add_argument(
        "--part",
        action="append",
        type=part_pair("--part", "MASK.png", bare=True),
        metavar="NAME",
        help="with --support auto: a part to look for (repeatable; default every part of the library)",
    )
    add_library_arg(p)
    add_scene_options(p)
    p.add_argument(
        "--every", type=int, default=_D.every, metavar="N", help="run on every N-th colour frame (default 1)"
    )
    p.add_argument(
        "--sync-tolerance",
        type=float,
        default=_D.tolerance_s,
        metavar="S",
        help=f"largest |colour - depth| header stamp difference of a pair, seconds (default {_D.tolerance_s}); "
        "colour frames without depth within it are reported and skipped",
    )
    p.add_argument(
        "--topic-prefix", default=_D.prefix, metavar="PREFIX", help=f"output namespace (default {_D.prefix})"
    )
    p.add_argument("--out-format", choices=("sqlite3", "mcap"), help="output bag storage (default: the input's)")
    p.add_argument(
        "--progress", action=argparse.BooleanOptionalAction, default=None, help="progress bar (default: on a terminal)"
    )
    p.add_argument("--out", required=True, metavar="OUT", help="output rosbag2 folder (must not exist)")
    p.set_defaults(func=cmd_stream)


def cmd_stream(args: argparse.Namespace) -> int:
    settings = StreamSettings(args.every, args.sync_tolerance, args.topic_prefix, args.out_format, args.progress)
    topics = Topics(args.image_topic, args.depth_topic, args.camera_info_topic)
    if args.support_name != AUTO and args.part:
        raise InputError(
            f"--part cannot be combined with --support {args.support_name}",
            "the library support brings its own parts; drop --part (or use --support auto)",
        )
    # the scene step's inputs as `affcorrs skill --support NAME|auto TARGET` takes them; TARGET is the bag
    args.support, args.target, args.support_depth = args.bag, None, None
    plan = plan_scene(args)
    index = index_bag(args.bag, topics, settings.tolerance_s)  # a bad bag fails before the model loads
    support = load_support_inputs(plan, args)
    run = prepare_scene_run(plan, args, support)
    key = {
        "support": plan.label,
        "rules": plan.rules,
        "memory": plan.settings.to_dict() if plan.auto else None,
        "skills": run.binding,
        "decision": run.decision,
        "provenance": run.model.provenance(),
        "affcorrs": __version__,
    }
    summary = stream_bag(args.bag, topics, args.out, run, list(plan.parts), key, settings, index)
    print(
        f"{summary.frames} colour frame(s), {summary.selected} selected, {summary.processed} processed"
        + (f" ({summary.resumed} from the killed run)" if summary.resumed else "")
        + f"; wrote {summary.messages} messages to {summary.out} ({summary.storage})"
    )
    if summary.unpaired:
        print(
            f"  {len(summary.unpaired)} frame(s) without a depth frame within {settings.tolerance_s} s, not processed: "
            + ", ".join(str(f["index"]) for f in summary.unpaired[:20])
            + (" ..." if len(summary.unpaired) > 20 else "")
        )
    for f in summary.failed:
        print(f"  frame {f['index']}: {f['error']}")
    for part, t in summary.topics.items():
        print(f"  {part}: {t['mask']}, {t['points']}, {t['pose']}")
    return 0
