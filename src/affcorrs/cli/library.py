"""``affcorrs library add | list | show | remove | export | import | import-umdi | check``."""

from __future__ import annotations

import argparse
import json
import logging

from ..datasets import umdi
from ..errors import InputError
from ..label.storage import Store, export_snapshot, is_url
from ..library.store import ADD_PART_HINTS, ENV_VAR, Library, LibraryError, check_name, wanted_parts
from .args import add_endpoint_arg, keypoint, part_pair

log = logging.getLogger(__name__)


def add_library_arg(p: argparse.ArgumentParser, suppress: bool = False) -> None:
    """The ``--library DIR`` option shared by ``library``, ``transfer``, ``skill`` and ``serve``
    (``suppress``: on a sub-action, so that it does not reset a value given before the action)."""
    p.add_argument(
        "--library",
        metavar="DIR",
        **({"default": argparse.SUPPRESS} if suppress else {}),
        help=f"library folder (default ${ENV_VAR}, else ~/.local/share/affcorrs/library)",
    )


def add_library_parser(sub: argparse._SubParsersAction) -> None:
    """Register ``affcorrs library``."""
    lp = sub.add_parser(
        "library",
        help="the affordance library: annotated supports with cached features",
        description="Manage a library of annotated supports (SQLite index + PNG/JSON files). "
        "`affcorrs transfer --support NAME` and `affcorrs skill --support NAME` use them.",
    )
    add_library_arg(lp)
    lsub = lp.add_subparsers(dest="library_command", metavar="ACTION", required=True)

    a = lsub.add_parser(
        "add",
        help="add a support: an image and its part masks (or --negative: an object without parts)",
        description="Add a support: an image and its part masks. With --negative, add an object that has "
        "none of the library's parts (a ball, a box, a plate): the memory votes with it to reject "
        "distractors; it is never transferred from.",
    )
    a.add_argument("name", metavar="NAME", help="support name (letters, digits, '_', '-', '.')")
    a.add_argument("image", metavar="IMAGE", help="support image")
    a.add_argument(
        "--part",
        action="append",
        type=part_pair("--part", "MASK.png"),
        default=[],
        metavar="NAME=MASK.png",
        help="a part mask (repeatable, at least one unless --negative), e.g. --part grasp=handle.png",
    )
    a.add_argument(
        "--negative",
        action="store_true",
        help="a negative entry: an object with none of the library's parts (no --part, --skill, --keypoint)",
    )
    a.add_argument("--class", dest="cls", metavar="CLASS", help="object class, e.g. mug")
    a.add_argument("--depth", metavar="D.png", help="16-bit depth of IMAGE in millimetres")
    a.add_argument("--camera", metavar="C.json", help="camera of IMAGE (fx, fy, cx, cy, depth_scale, pose)")
    a.add_argument(
        "--skill",
        action="append",
        type=part_pair("--skill", "SKILL"),
        default=[],
        metavar="PART=SKILL",
        help="bind PART to SKILL (grasp, contain, none); default grasp/wrap-grasp -> grasp, contain -> contain",
    )
    a.add_argument("--keypoint", action="append", type=keypoint, metavar="ROW,COL", help="support keypoint")
    a.add_argument("--notes", default="", help="free text")
    a.add_argument("--replace", action="store_true", help="overwrite a support of the same name")
    add_library_arg(a, suppress=True)
    a.set_defaults(func=cmd_add)

    ls = lsub.add_parser("list", help="list the supports")
    ls.add_argument("--json", action="store_true", help="print JSON")
    add_library_arg(ls, suppress=True)
    ls.set_defaults(func=cmd_list)

    sh = lsub.add_parser("show", help="show one support")
    sh.add_argument("name", metavar="NAME")
    add_library_arg(sh, suppress=True)
    sh.set_defaults(func=cmd_show)

    rm = lsub.add_parser(
        "remove",
        help="remove supports (all of the names, or none when one is unknown)",
        description="Remove one or more supports in one change: every name is checked first, and when "
        "one is unknown nothing is removed. A removal interrupted at any point is undone or finished "
        "by `affcorrs library check --fix`.",
    )
    rm.add_argument("names", nargs="+", metavar="NAME")
    add_library_arg(rm, suppress=True)
    rm.set_defaults(func=cmd_remove)

    ex = lsub.add_parser(
        "export",
        help="copy supports to a folder of PNG + JSON (readable without affcorrs), or to object storage",
        description="Copy supports to a folder (DIR/<NAME>/support.json and its PNGs), or, for --to "
        "s3://BUCKET/PREFIX, write them there as a read-only library snapshot that `affcorrs label "
        "--library s3://BUCKET/PREFIX` reads on every machine (docs/labelling.md).",
    )
    ex.add_argument("names", nargs="+", metavar="NAME")
    ex.add_argument(
        "--to",
        required=True,
        metavar="DIR|s3://BUCKET/PREFIX",
        help="output folder (DIR/<NAME>/support.json, ...), or an object prefix for a library snapshot",
    )
    add_endpoint_arg(ex)
    add_library_arg(ex, suppress=True)
    ex.set_defaults(func=cmd_export)

    im = lsub.add_parser(
        "import",
        help="import supports written by `library export` (all or none)",
        description="Import a folder written by `affcorrs library export` in one change: all of its "
        "supports or, when one is refused or the import is killed, none. Supports equal to the "
        "library's are left as they are, so a rerun succeeds.",
    )
    im.add_argument("src", metavar="DIR")
    im.add_argument("--replace", action="store_true", help="overwrite supports of the same names")
    add_library_arg(im, suppress=True)
    im.set_defaults(func=cmd_import)

    um = lsub.add_parser("import-umdi", help="add every UMD_i object as a support (its affordance masks as parts)")
    um.add_argument("--data", metavar="DIR", help="UMD_i folder (default $AFFCORRS_UMDI)")
    um.add_argument("--class", dest="classes", action="append", metavar="CLASS", help="only this class (repeatable)")
    um.add_argument(
        "--exclude-class",
        dest="exclude",
        action="append",
        metavar="CLASS",
        help="leave this class out (repeatable), e.g. to try the memory on objects it has not seen",
    )
    um.add_argument("--replace", action="store_true", help="overwrite supports of the same names")
    add_library_arg(um, suppress=True)
    um.set_defaults(func=cmd_import_umdi)

    ck = lsub.add_parser(
        "check",
        help="check every entry (files, sizes, JSON, sha256) and the index",
        description="Check the index and every entry. Exit 0 when nothing is wrong (after the "
        "repairs asked for), 1 otherwise. Run the repairs while no other process "
        "writes the library.",
    )
    ck.add_argument(
        "--fix",
        action="store_true",
        help="remove the leftovers of interrupted writes (never an intact support the index lacks)",
    )
    ck.add_argument(
        "--rebuild-index",
        action="store_true",
        help="rebuild index.sqlite from the intact entries (a damaged index is kept beside it as "
        "index.sqlite.damaged-<time>); support.json files are trusted as they are now",
    )
    add_library_arg(ck, suppress=True)
    ck.set_defaults(func=cmd_check)


def open_library(args: argparse.Namespace):
    return Library(getattr(args, "library", None))


def cmd_add(args: argparse.Namespace) -> int:
    if args.negative:
        clash = [f for f, v in (("--part", args.part), ("--skill", args.skill), ("--keypoint", args.keypoint)) if v]
        if clash:
            raise InputError(
                f"--negative cannot be combined with {', '.join(clash)}: a negative entry is an object without parts",
                f"drop {', '.join(clash)} to add {args.name} as a negative, or drop --negative to add a support",
            )
    elif not args.part:
        raise InputError(
            "no --part given",
            "give --part NAME=MASK.png (repeatable), or --negative for an object with none of the library's parts",
        )
    parts = dict(args.part)
    if len(parts) != len(args.part):
        raise InputError("a part name is given twice", "give each --part a distinct NAME")
    lib = open_library(args)
    e = lib.add(
        args.name,
        args.image,
        parts,
        negative=args.negative,
        cls=args.cls,
        depth=args.depth,
        camera=args.camera,
        skills=dict(args.skill),
        keypoints=args.keypoint,
        notes=args.notes,
        replace=args.replace,
    )
    desc = (
        "negative: no parts" if e.negative else ", ".join(f"{p}->{v.get('skill') or '-'}" for p, v in e.parts.items())
    )
    print(f"added {e.name!r} ({desc}) to {lib.root}")
    return 0


def cmd_list(args: argparse.Namespace) -> int:
    lib = open_library(args)
    rows = [e.summary() for e in lib.entries()]
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    if not rows:
        print(f"no supports in {lib.root}")
    for r in rows:
        parts = "(negative)" if r["negative"] else ", ".join(f"{p}->{s}" if s else p for p, s in r["parts"].items())
        print(
            f"{r['name']:24s} {r['class'] or '-':12s} {r['size'][1]}x{r['size'][0]}"
            f"{' depth' if r['has_depth'] else ''}{' camera' if r['has_camera'] else ''}  {parts}"
        )
    return 0


def cmd_show(args: argparse.Namespace) -> int:
    lib = open_library(args)
    e = lib.get(args.name)
    e.verify()
    print(json.dumps({**e.summary(), "path": str(e.path)}, indent=2))
    return 0


def cmd_remove(args: argparse.Namespace) -> int:
    lib = open_library(args)
    names = lib.remove_many(args.names)
    print(f"removed {', '.join(map(repr, names))}")
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    lib = open_library(args)
    if is_url(args.to):
        m = export_snapshot(lib, args.names, args.to, Store(args.endpoint_url))
        print(f"exported {len(m['supports'])} support(s) to {args.to} as a library snapshot (digest {m['digest']})")
        return 0
    paths = lib.export(args.names, args.to)
    print(f"exported {len(paths)} support(s) to {args.to}")
    return 0


def cmd_import(args: argparse.Namespace) -> int:
    lib = open_library(args)
    names = lib.import_dir(args.src, replace=args.replace)
    print(f"imported {', '.join(names)} (generation {lib.generation()})")
    return 0


def cmd_import_umdi(args: argparse.Namespace) -> int:
    lib = open_library(args)
    samples = umdi.load_dataset(args.data)
    classes = sorted({s.cls for s in samples})
    for flag, given in (("--class", args.classes), ("--exclude-class", args.exclude)):
        unknown = sorted(set(given or ()) - set(classes))
        if unknown:
            raise InputError(
                f"{flag} {', '.join(unknown)}: no such UMD_i class",
                f"the classes are {', '.join(classes)}",
            )
    if args.classes:
        samples = [s for s in samples if s.cls in set(args.classes)]
    if args.exclude:
        samples = [s for s in samples if s.cls not in set(args.exclude)]
    presence = umdi.affordance_presence(samples)
    existing = set(lib.names())
    todo = [s for s in samples if args.replace or s.name not in existing]
    skipped = len(samples) - len(todo)

    added = lib.add_many(umdi.support_records(todo, presence), replace=args.replace)  # one change: all of them or none
    print(
        f"added {len(added)} UMD_i support(s) to {lib.root}"
        + (f"; {skipped} already there (--replace)" if skipped else "")
    )
    return 0


def cmd_check(args: argparse.Namespace) -> int:
    lib = open_library(args)
    if args.rebuild_index:
        changed = lib.rebuild_index()
        print(
            f"index rebuilt: {len(changed['kept']) + len(changed['added'])} support(s)"
            + "".join(f"; {k}: {', '.join(v)}" for k, v in changed.items() if k != "kept" and v)
        )
    problems = lib.check(fix=args.fix)
    try:
        n = len(lib.names())
    except LibraryError:  # a damaged index: check reported it
        n = 0
    for p in problems:
        print(f"{'fixed' if args.fix and p.fixable else 'problem'}: {p}")
    bad = [p for p in problems if not (args.fix and p.fixable)]
    print(
        f"{n} support(s) checked; {len(bad)} problem(s)" + (f", {len(problems) - len(bad)} fixed" if args.fix else "")
    )
    if any(p.fixable for p in bad):
        print("  fix: `affcorrs library check --fix` removes the leftovers of interrupted writes")
    if any(p.rebuild for p in bad):
        print(
            "  fix: `affcorrs library check --rebuild-index` rebuilds the index from the intact entries "
            "(re-add any support it cannot restore)"
        )
    return 1 if bad else 0


def library_support_args(args: argparse.Namespace, support_meta: str, target_meta: str):
    """For ``transfer`` / ``skill``: ``(Library or None, support image or None, target image)``.

    With ``--support NAME`` the one positional is the target and ``--part`` (and the other
    support inputs) must not be given; without it both images and ``--part`` are needed.
    """
    name = getattr(args, "support_name", None)
    if name is not None:
        check_name(name)
        if args.target is not None:
            raise InputError(
                f"with --support {name} give only {target_meta}, not {support_meta} too",
                f"drop {support_meta}, or drop --support to use an image and --part masks",
            )
        if args.support is None:
            raise InputError(f"{target_meta} is missing", f"give {target_meta} after --support {name}")
        clash = [
            f
            for f, v in (
                ("--part", args.part),
                ("--keypoint", getattr(args, "keypoint", None)),
                ("--support-depth", getattr(args, "support_depth", None)),
            )
            if v
        ]
        if clash:
            raise InputError(
                f"{', '.join(clash)} cannot be combined with --support {name}",
                f"the library support brings its own parts, keypoints and depth "
                f"(`affcorrs library show {name}`); drop {', '.join(clash)}",
            )
        return Library(getattr(args, "library", None)), None, args.support
    if args.support is None or args.target is None:
        raise InputError(
            f"{support_meta} and {target_meta} are needed",
            f"give both images, or --support NAME (a library support) and {target_meta}",
        )
    if not args.part:
        raise InputError(
            "no --part given", "give --part NAME=MASK.png (repeatable), or --support NAME from the library"
        )
    return None, args.support, args.target


def memory_library(path: str | None, wanted: list[str], top_k: int) -> tuple[Library, list[str]]:
    """``--support auto``: the library and the parts to look for (``wanted``, or every part of its
    positive entries), checked before any model loads.

    Raises:
        InputError: ``top_k < 1``.  LibraryError: no support with parts, or none with a wanted
        part (the message names it and how to add one).
    """
    if top_k < 1:
        raise InputError(f"--top-k must be at least 1, got {top_k}", "use e.g. --top-k 3")
    lib = Library(path)
    entries = lib.entries()
    positives = sorted({p for e in entries if not e.negative for p in e.parts})
    return lib, wanted_parts(positives, bool(entries), wanted, f"the library {lib.root}", *ADD_PART_HINTS)
