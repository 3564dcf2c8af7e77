"""``affcorrs label``: label a corpus of images with the parts of library supports.

``--support auto [--part NAME ...] [--top-k K --fusion R --views V]`` makes the library a
memory (:mod:`affcorrs.memory`): each image's parts come from its K best-retrieved supports,
their score maps fused; every row records whether the part is there (``present``) and the
supports used with their retrieval scores and fusion weights (``supports``, JSON). The library
and the parts are checked (:func:`affcorrs.cli.library.memory_library`) before the model loads.

Besides the inputs, the engine and the model, two options bound what one bad file can cost:

* ``--read-timeout SECONDS`` (default 30, > 0): an image whose bytes are not read by then
  (a hung network mount) gets error rows and the run goes on; a FIFO, device or socket in
  the corpus gets error rows at once (only regular files are read).
* ``--flush-every N`` (default 50 images, >= 1): the finished rows are written to
  ``OUT/chunks/`` at least every N images (local engine: and every 60 s; Ray: blocks of at
  most N images), so the rows of a run that is killed or stuck survive and the next run
  into the same ``OUT`` resumes from them.

``--images``, ``--out`` and ``--library`` may be ``s3://BUCKET/PREFIX`` URLs (``--endpoint-url``
for an S3-compatible store; the keys from the AWS environment, never recorded): the library is
then a snapshot written by ``affcorrs library export NAME... --to s3://...``.

``--camera FILE [--depth-suffix _depth.png]`` adds each found part's skill from the image's
depth beside it (``NAME_depth.png`` for ``NAME.png``): the columns ``skill``, ``skill_output``
(the skill's JSON with its 6-DoF ``pose``, as ``affcorrs skill`` and the service write it) and
``skill_error``.

A run works on one state of the library (printed with its generation): when the library
changes during the run, it stops with exit code 2 and one line saying how to resume (rerun the
same command); rows labelled under a state that differs for them are labelled again then, and
the summary line says how many. When ``labels.parquet`` cannot be written (a full disk, a
read-only folder) the run exits 2 naming the file and the fix; the rows stay in ``OUT/chunks/``.
"""

from __future__ import annotations

import argparse
import logging

from ..camera import load_camera
from ..errors import InputError
from ..label.storage import Store, is_url, join
from ..library.store import check_part_name
from ..memory import AUTO
from .args import (
    add_endpoint_arg,
    add_memory_args,
    add_model_args,
    config_from_args,
    memory_settings,
    resolve_backbone,
)
from .library import add_library_arg, memory_library

log = logging.getLogger(__name__)

__all__ = ["add_label_parser", "cmd_label"]

# the defaults of affcorrs.label.run (DEFAULT_READ_TIMEOUT, DEFAULT_FLUSH_EVERY), repeated here so
# that registering the command imports no pyarrow (a test checks that they agree)
DEFAULT_READ_TIMEOUT = 30.0
DEFAULT_FLUSH_EVERY = 50


def _part_name(text: str) -> str:
    try:
        return check_part_name(text)
    except InputError as exc:
        raise argparse.ArgumentTypeError(f"{exc.message}: {exc.hint}") from None


def add_label_parser(sub: argparse._SubParsersAction) -> None:
    """Register ``affcorrs label``."""
    p = sub.add_parser(
        "label",
        help="label a corpus of images with the parts of library supports (parquet, local or Ray)",
        description="Transfer the parts of each --support (from the library) to every image of --images and write "
        "OUT/labels.parquet: one row per image, support and part with the columns image, support, part, "
        "rle (COCO RLE as JSON), score (mean score over the mask), fraction (of the image) and error "
        "(null when it worked), the provenance in its metadata and in OUT/provenance.json. A rerun into "
        "the same OUT skips what is done; a failed image is an error row, not the end of the run. With "
        "--support auto the library is a memory: each image's parts come from its --top-k best-retrieved "
        "supports, fused, and each row also records present and the supports used (JSON).",
    )
    add_library_arg(p)
    p.add_argument(
        "--support",
        dest="supports",
        action="append",
        required=True,
        metavar="NAME",
        help="a library support (repeatable); `affcorrs library list` shows them; `auto`: the library as a "
        "memory (each image's parts from its --top-k best-retrieved supports, fused; docs/labelling.md)",
    )
    p.add_argument(
        "--part",
        dest="parts",
        action="append",
        type=_part_name,
        metavar="NAME",
        help="with --support auto: a part to look for (repeatable; default every part of the library)",
    )
    p.add_argument(
        "--images",
        required=True,
        metavar="DIR|GLOB|LIST.txt|FILE.parquet|s3://BUCKET/PREFIX",
        help="a folder (recursive), a glob ('data/**/*.jpg'), a text file of paths (one a line, '#' "
        "comments), a parquet table with a string column 'image', or every image object under an s3:// prefix",
    )
    p.add_argument(
        "--out",
        required=True,
        metavar="DIR|s3://BUCKET/PREFIX",
        help="output folder or object prefix (labels.parquet, provenance.json)",
    )
    p.add_argument(
        "--engine",
        choices=["local", "ray"],
        default="local",
        help="local: this process or --workers processes (default); ray: Ray Data with an actor pool",
    )
    p.add_argument(
        "--workers",
        type=int,
        default=1,
        metavar="N",
        help="worker processes (local) or actors (ray), each holding the model and supports (default 1)",
    )
    p.add_argument("--threads", type=int, metavar="N", help="torch threads (ray: CPUs) per worker (default CPUs / N)")
    p.add_argument(
        "--address",
        metavar="ray://HOST:PORT|auto",
        help="with --engine ray: the cluster to run on (default: start a local Ray)",
    )
    p.add_argument(
        "--read-timeout",
        type=float,
        default=DEFAULT_READ_TIMEOUT,
        metavar="SECONDS",
        help="an image not read within SECONDS (a hung network mount) gets error rows and the run goes "
        "on; a FIFO, device or socket gets error rows at once (default %(default)g, > 0)",
    )
    p.add_argument(
        "--flush-every",
        type=int,
        default=DEFAULT_FLUSH_EVERY,
        metavar="N",
        help="write the finished rows to OUT/chunks/ at least every N images (local: also every 60 s; "
        "ray: blocks of at most N images), so a killed or stuck run keeps them (default "
        "%(default)d, >= 1)",
    )
    p.add_argument(
        "--camera",
        metavar="FILE",
        help="the corpus' camera (JSON/YAML: fx, fy, cx, cy, depth_scale, pose as for affcorrs skill): each found "
        "part's skill and 6-DoF pose from the image's depth beside it, in the columns skill, skill_output, skill_error",
    )
    p.add_argument(
        "--depth-suffix",
        default="_depth.png",
        metavar="SUFFIX",
        help="with --camera: image NAME.EXT's depth is NAME + SUFFIX (default %(default)s; files with it are not "
        "labelled as images)",
    )
    p.add_argument("--png", action="store_true", help="also write OUT/masks/<image>/<support>/<part>.png (0/255)")
    p.add_argument("--overwrite", action="store_true", help="delete the labels already in OUT instead of resuming")
    p.add_argument(
        "--progress",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="progress bar (default: when stderr is a terminal)",
    )
    add_endpoint_arg(p)
    add_memory_args(p)
    add_model_args(p)
    p.set_defaults(func=cmd_label)


def cmd_label(args: argparse.Namespace) -> int:
    try:
        import pyarrow  # noqa: F401
    except ImportError:
        raise InputError("affcorrs label needs pyarrow", 'pip install "affcorrs[label]"') from None
    from ..label.core import LabelSkills  # (as label.run: pyarrow, only when `affcorrs label` runs)
    from ..label.run import label_corpus, open_library  # imports pyarrow: only `affcorrs label` runs it

    library = getattr(args, "library", None)
    parts = args.parts or []
    auto = AUTO in args.supports
    if auto and len(args.supports) > 1:
        raise InputError(
            f"--support {AUTO} cannot be combined with named supports",
            f"label with --support {AUTO} into one --out, and with the named supports into another",
        )
    if parts and not auto:
        raise InputError(
            "--part is for --support auto (a named support brings its own parts)", "drop --part, or use --support auto"
        )
    settings = memory_settings(args)
    skills = LabelSkills(load_camera(args.camera), args.depth_suffix) if args.camera else None
    store = Store(args.endpoint_url)
    if auto:  # the library and its parts, checked before the model loads
        lib = open_library(library, store)  # never creates one (a snapshot: downloaded once)
        _, parts = memory_library(str(lib.root) if is_url(library) else library, parts, settings.top_k)
    s = label_corpus(
        library,
        args.supports,
        args.images,
        args.out,
        engine=args.engine,
        workers=args.workers,
        threads=args.threads,
        address=args.address,
        png=args.png,
        overwrite=args.overwrite,
        backbone=resolve_backbone(args.backbone, args.weights),
        weights=args.weights,
        config=config_from_args(args),
        device=args.device,
        progress=args.progress,
        read_timeout=args.read_timeout,
        flush_every=args.flush_every,
        parts=parts or None,
        memory=settings,
        endpoint_url=args.endpoint_url,
        skills=skills,
    )
    rate = s.run.get("images_per_second")
    if s.relabelled:
        r = s.relabelled
        print(
            f"the library changed since the last run: {r['rows']} row(s) of {r['images']} image(s) labelled "
            f"under generation {r['generation']} were labelled again"
        )
    print(
        f"labelled {s.n_labelled} image(s) ({s.n_skipped} done before) of {s.n_images} against "
        f"{', '.join(args.supports)}"
        + (f" (parts {', '.join(parts)}, top-{settings.top_k} {settings.fusion})" if auto else "")
        + f" on {args.engine}"
        + (f" at {rate:.2f} images/s" if rate else "")
        + (f" with library {s.library['library']!r} generation {s.library['generation']}" if s.library else "")
        + f" -> {join(s.out, 'labels.parquet')} ({s.table.num_rows} rows)"
    )
    if s.failed:
        print(
            f"{len(s.failed)} image(s) failed (their rows carry the error), e.g. {next(iter(s.failed))}: "
            f"{next(iter(s.failed.values()))}"
        )
    return 0
