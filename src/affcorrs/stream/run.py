"""``affcorrs stream``'s driver: every (``every``-th) frame of an RGB-D bag through the scene step,
a rosbag2 of masks, part clouds and poses out, resumable.

State on disk: ``OUT.partial/run.json`` (the run key: the input bag's fingerprint, the topics, the
settings and the caller's key: support, parts, rules, model provenance) and one
``OUT.partial/frames/<index>.npz`` per frame done, each written atomically. A killed run leaves
them; a rerun with the same key skips the frames done (another key is refused, naming what
differs). When every frame is done the output bag is written at once into
``OUT.partial/bag``, with ``stream.json`` (the summary) beside its ``metadata.yaml``, renamed
to ``OUT`` and the state removed: ``OUT`` exists only complete.

Output topics, per part (``<prefix>/<part>/...``, the part name made a topic token):
``mask`` (``sensor_msgs/Image`` mono8 0/255, the colour frame's stamp and frame_id), ``points``
(``PointCloud2``: x y z float32, part object uint32, score float32, in the camera's optical
frame) and ``pose`` (``PoseStamped``, one per object whose skill ran, in execution order); and
``<prefix>/skills`` (``std_msgs/String``: the frame's objects as ``affcorrs skill``'s
skills.json writes them, poses with their approach and opening).
"""

from __future__ import annotations

import io
import json
import logging
import shutil
import sys
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from ..camera import Camera
from ..errors import AffCorrsError, ConfigError, InputError
from ..inputs import load_depth
from ..outputs import save_json, to_jsonable, write_bytes_atomic
from ..scenes import SceneResult
from ..skills.cloud import POINT_DTYPE, PartCloud
from ..skills.pose import Pose
from .bag import BagIndex, FrameRef, Topics, index_bag, iter_frames, write_bag
from .messages import (
    MSG_CLOUD,
    MSG_IMAGE,
    MSG_POSE,
    MSG_STRING,
    cloud_message,
    mask_message,
    pose_message,
    string_message,
    topic_token,
)

log = logging.getLogger(__name__)

__all__ = ["SceneFn", "StreamSettings", "StreamSummary", "output_topics", "stream_bag"]

#: the scene step of one frame: ``(rgb (H, W, 3) uint8, depth (H, W) metres, camera) -> SceneResult``
SceneFn = Callable[[np.ndarray, np.ndarray, Camera], SceneResult]
STORAGES = ("sqlite3", "mcap")


@dataclass(frozen=True)
class StreamSettings:
    """Options of ``affcorrs stream``.

    Attributes:
        every: run the scene step on every ``every``-th colour frame (1: all).
        tolerance_s: largest |colour stamp - depth stamp| (seconds) of a pair.
        prefix: the output topics' namespace.
        storage: the output bag's storage, ``sqlite3`` or ``mcap``; None: the input's.
        progress: a progress bar on stderr; None: when stderr is a terminal.
    """

    every: int = 1
    tolerance_s: float = 0.02
    prefix: str = "/affcorrs"
    storage: str | None = None
    progress: bool | None = None

    def __post_init__(self) -> None:
        if self.every < 1:
            raise ConfigError(f"--every must be at least 1, got {self.every}", "use --every 1 for every frame")
        if not self.tolerance_s >= 0:
            raise ConfigError(f"--sync-tolerance must be >= 0 s, got {self.tolerance_s}", "use e.g. 0.02")
        if self.storage is not None and self.storage not in STORAGES:
            raise ConfigError(f"--out-format must be one of {list(STORAGES)}", "use sqlite3 or mcap")
        if not (self.prefix.startswith("/") and all(topic_token(t) == t for t in self.prefix.strip("/").split("/"))):
            raise ConfigError(
                f"--topic-prefix {self.prefix!r} is not a ROS namespace", "use e.g. /affcorrs (letters, digits, _)"
            )


@dataclass
class StreamSummary:
    """What a stream run did (``OUT/stream.json``)."""

    out: str
    frames: int
    selected: int
    processed: int
    resumed: int
    failed: list[dict[str, Any]]
    unpaired: list[dict[str, Any]]
    topics: dict[str, dict[str, str]]
    messages: int
    storage: str
    #: wall seconds per phase: ``index`` (reading the bag's index), ``frames`` (every frame),
    #: ``scene`` (of ``frames``: the scene step itself; the rest decodes and saves state),
    #: ``write`` (the output bag)
    seconds: dict[str, float] = field(default_factory=dict)


def output_topics(part_names: Sequence[str], prefix: str) -> dict[str, dict[str, str]]:
    """Part -> its ``mask``, ``points`` and ``pose`` topics (InputError when two parts' topic
    tokens are the same)."""
    out: dict[str, dict[str, str]] = {}
    seen: dict[str, str] = {}
    base = prefix.rstrip("/")
    for n in part_names:
        tok = topic_token(n)
        if tok in seen:
            raise InputError(
                f"parts {seen[tok]!r} and {n!r} map to the same topic name {tok!r}",
                "rename one of the parts in the library",
            )
        seen[tok] = n
        out[n] = {k: f"{base}/{tok}/{k}" for k in ("mask", "points", "pose")}
    return out


def _partial(out: Path) -> Path:
    return out.with_name(out.name + ".partial")


def _start(out: Path, key: dict[str, Any]) -> tuple[Path, set[int]]:
    """The state folder (made, or a killed run's checked against ``key``) and the frames done."""
    if out.exists():
        raise InputError(f"output {out} exists", "choose another --out, or remove it to stream again")
    state = _partial(out)
    frames = state / "frames"
    run = state / "run.json"
    if run.exists():
        old = json.loads(run.read_text())
        if old != key:
            diff = sorted(k for k in set(old) | set(key) if old.get(k) != key.get(k))
            raise InputError(
                f"{state} holds a killed run with other inputs or settings (differ: {', '.join(diff)})",
                f"rerun with that run's options to resume it, or remove {state} to start over",
            )
        done = {int(p.stem) for p in frames.glob("*.npz")}
        return state, done
    frames.mkdir(parents=True, exist_ok=True)
    save_json(run, key)
    return state, set()


def _save_frame(
    path: Path, ref: FrameRef, meta: dict[str, Any], masks: Mapping[str, np.ndarray], cloud: np.ndarray
) -> None:
    buf = io.BytesIO()
    arrays = {f"mask_{k}": np.packbits(m, axis=None) for k, m in enumerate(masks.values())}
    meta = {**meta, "index": ref.index, "mask_parts": list(masks)}
    arrays["meta"] = np.frombuffer(json.dumps(to_jsonable(meta)).encode(), np.uint8)
    arrays["cloud"] = cloud
    np.savez(buf, **arrays)  # type: ignore[arg-type]  # the stubs match **arrays against allow_pickle
    write_bytes_atomic(path, buf.getvalue())


def _load_frame(path: Path, shape: tuple[int, int]) -> tuple[dict[str, Any], dict[str, np.ndarray], np.ndarray]:
    with np.load(path, allow_pickle=False) as z:
        meta = json.loads(z["meta"].tobytes().decode())
        n = shape[0] * shape[1]
        masks = {
            p: np.unpackbits(z[f"mask_{k}"], count=n).astype(bool).reshape(shape)
            for k, p in enumerate(meta["mask_parts"])
        }
        return meta, masks, z["cloud"]


def _run_frame(
    scene_fn: SceneFn, frame: Any, topics: Topics, part_names: Sequence[str]
) -> tuple[dict[str, Any], dict[str, np.ndarray], np.ndarray]:
    """One frame through the scene step: its meta (objects, poses), part masks and cloud points."""
    ref = frame.ref
    h, w = frame.rgb.shape[:2]
    depth_m = load_depth(
        frame.depth, (h, w), name=f"depth of frame {ref.index} ({topics.depth})", depth_scale=frame.depth_scale or 0.001
    )
    scene = scene_fn(frame.rgb, depth_m, frame.camera)
    cloud = scene.part_cloud(frame.rgb, depth_m, frame.camera, part_names)
    poses = [
        {"part": n, "object": o.instance.id, "order": o.order, "skill": p.skill, "pose": p.skill_output["pose"]}
        for o in scene.accepted
        for n, p in o.parts.items()
        if p.skill_output and p.skill_output.get("pose")
    ]
    meta = {
        "stamp": {"sec": ref.stamp.sec, "nanosec": ref.stamp.nanosec},
        "frame_id": frame.camera.output_frame,
        "depth_dt_s": ref.dt,
        "order": [o.instance.id for o in scene.accepted],
        "objects": [o.to_dict() for o in scene.objects],
        "cloud": cloud.summary(),
        "poses": poses,
        "error": None,
    }
    masks = scene.part_masks()
    return meta, {n: masks.get(n, np.zeros((h, w), bool)) for n in part_names}, cloud.points


def _out_messages(
    state: Path,
    index: BagIndex,
    done: Sequence[FrameRef],
    part_names: Sequence[str],
    topics: dict[str, dict[str, str]],
    prefix: str,
) -> Iterator[tuple[str, str, int, memoryview]]:
    """The output bag's messages, frame by frame in colour order, read back from the state."""
    names = tuple(part_names)
    for ref in done:
        meta, masks, points = _load_frame(state / "frames" / f"{ref.index:08d}.npz", index.shape)
        stamp = ref.stamp
        yield f"{prefix.rstrip('/')}/skills", MSG_STRING, ref.bag_ns, string_message(json.dumps(to_jsonable(meta)))
        if meta["error"] is not None:
            continue
        for pid, n in enumerate(names):
            yield topics[n]["mask"], MSG_IMAGE, ref.bag_ns, mask_message(stamp, masks[n])
            sub = PartCloud(points[points["part"] == pid], names, meta["frame_id"])
            yield topics[n]["points"], MSG_CLOUD, ref.bag_ns, cloud_message(stamp, sub, meta["frame_id"])
        for p in meta["poses"]:
            yield topics[p["part"]]["pose"], MSG_POSE, ref.bag_ns, pose_message(stamp, Pose.from_dict(p["pose"]))


def stream_bag(
    bag: str | Path,
    topics: Topics,
    out: str | Path,
    scene_fn: SceneFn,
    part_names: Sequence[str],
    key: Mapping[str, Any],
    settings: StreamSettings | None = None,
    index: BagIndex | None = None,
) -> StreamSummary:
    """Stream an RGB-D bag through ``scene_fn`` into a new bag ``out``.

    Args:
        bag: the input rosbag2 folder (sqlite3 or MCAP).
        topics: its colour, depth and CameraInfo topics.
        out: the output rosbag2 folder (must not exist; its state ``OUT.partial`` may).
        scene_fn: the scene step (``affcorrs skill``'s, prepared once).
        part_names: the part-name table (the ids of the clouds' ``part``).
        key: what else makes the run (support, parts, rules, model provenance): a rerun resumes
            only with the same key.
        index: :func:`~affcorrs.stream.bag.index_bag` of the bag when the caller made it already.

    Raises:
        InputError: a bad bag (see :func:`~affcorrs.stream.bag.index_bag`), ``out`` existing, a
            partial run of another key.
    """
    cfg = settings or StreamSettings()
    bag, out = Path(bag), Path(out).absolute()
    t0 = time.perf_counter()
    index = index or index_bag(bag, topics, cfg.tolerance_s)
    storage = cfg.storage or index.storage
    out_topics = output_topics(part_names, cfg.prefix)
    selected = [f for f in index.frames if f.index % cfg.every == 0]
    unpaired = [f for f in selected if f.depth_index is None]
    paired = [f for f in selected if f.depth_index is not None]
    for f in unpaired:
        log.warning(
            "frame %d (stamp %d.%09d): no depth frame within %g s: not processed",
            f.index,
            f.stamp.sec,
            f.stamp.nanosec,
            cfg.tolerance_s,
        )
    run_key = {
        "bag": index.fingerprint,
        "topics": asdict(topics),
        "settings": {k: v for k, v in asdict(cfg).items() if k != "progress"},
        "parts": list(part_names),
        **to_jsonable(dict(key)),
    }
    state, done = _start(out, run_key)
    todo = [f.index for f in paired if f.index not in done]
    t1 = time.perf_counter()
    show = sys.stderr.isatty() if cfg.progress is None else cfg.progress
    failed: list[dict[str, Any]] = []
    t_scene = 0.0  # of the frames phase: the scene step itself (the rest is decoding and saving state)
    with tqdm(total=len(todo), desc="stream", unit="frame", file=sys.stderr, disable=not show) as bar:
        for frame in iter_frames(bag, topics, index, todo):
            ts = time.perf_counter()
            try:
                meta, masks, points = _run_frame(scene_fn, frame, topics, part_names)
            except AffCorrsError as exc:  # this frame cannot be used (e.g. no valid depth): say so, go on
                log.warning("frame %d: %s", frame.ref.index, exc.message)
                meta = {"stamp": {"sec": frame.ref.stamp.sec, "nanosec": frame.ref.stamp.nanosec}, "error": exc.message}
                masks, points = {}, np.zeros(0, POINT_DTYPE)
            t_scene += time.perf_counter() - ts
            _save_frame(state / "frames" / f"{frame.ref.index:08d}.npz", frame.ref, meta, masks, points)
            bar.update(1)
    t2 = time.perf_counter()
    finished = paired
    missing = [f.index for f in finished if not (state / "frames" / f"{f.index:08d}.npz").exists()]
    if missing:  # the second pass met other messages than the first (the bag changed under the run)
        raise InputError(f"bag {bag}: frames {missing[:5]} were not delivered on the second read", "rerun the stream")
    tmp = state / "bag"
    if tmp.exists():  # a run killed while writing the output
        shutil.rmtree(tmp)
    n = write_bag(tmp, storage, _out_messages(state, index, finished, part_names, out_topics, cfg.prefix))
    for f in finished:
        meta, _, _ = _load_frame(state / "frames" / f"{f.index:08d}.npz", index.shape)
        if meta["error"] is not None:
            failed.append({"index": f.index, "stamp": meta["stamp"], "error": meta["error"]})
    summary = StreamSummary(
        out=str(out),
        frames=len(index.frames),
        selected=len(selected),
        processed=len(todo),
        resumed=len(paired) - len(todo),
        failed=failed,
        unpaired=[{"index": f.index, "stamp": {"sec": f.stamp.sec, "nanosec": f.stamp.nanosec}} for f in unpaired],
        topics=out_topics,
        messages=n,
        storage=storage,
        seconds={"index": t1 - t0, "frames": t2 - t1, "scene": t_scene, "write": time.perf_counter() - t2},
    )
    save_json(tmp / "stream.json", {**asdict(summary), "run": run_key})
    tmp.rename(out)
    shutil.rmtree(state)
    return summary
