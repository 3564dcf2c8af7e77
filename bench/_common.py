"""What the UMD_i bench scripts share: their common options, and a JSON report written whole or not at all."""

from __future__ import annotations

import argparse
import json
import os
import tempfile


def umdi_parser(doc: str) -> argparse.ArgumentParser:
    """A parser with the options every UMD_i script takes: backbone, weights, data, target mask."""
    ap = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--backbone", default="vgg16_hed")
    ap.add_argument("--weights", help="weights file (default: the backbone's own source)")
    ap.add_argument("--data", help="UMD_i folder (default: ../shared/data/UMD_i or $AFFCORRS_UMDI)")
    ap.add_argument(
        "--target-mask",
        default="object",
        choices=["object", "saliency"],
        help="target foreground: the dataset object mask, or the pipeline's own",
    )
    return ap


def emit(report: dict, out: str | None) -> None:
    """Print ``report`` as JSON and, with ``out``, write it there atomically (temp file + rename)."""
    print(json.dumps(report, indent=2))
    if not out:
        return
    folder = os.path.dirname(out) or "."
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=folder, suffix=".json.tmp")
    try:
        with os.fdopen(fd, "w") as fh:
            json.dump(report, fh, indent=2)
        os.replace(tmp, out)
    except BaseException:
        os.unlink(tmp)
        raise
