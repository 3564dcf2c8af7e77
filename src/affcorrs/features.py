"""One image -> its dense descriptors: the backbone pass and the descriptor assembly.

Section 3.1: descriptors are the backbone's ``facet`` at ``layer`` on a patch grid of
stride ``stride`` at ``load_size``, log-binned (Amir et al. 2021) and L2-normalised.
With ``Config.crop`` ``object`` the backbone sees only a window of the resized image
(:class:`CropBox`: the object's box plus :data:`CROP_MARGIN`, on the patch grid) and the
descriptors are painted back at their places in the full image's grid (:func:`describe`'s
``crop``).  The offline backbones may append two cue blocks (``Config.color_weight``,
``Config.depth_weight``, see :func:`append_cue`); with both weights 0 the descriptors are
exactly the paper's.

:func:`describe` is a pure function of the image, its depth, the backbone and the
config; :class:`ImageFeatures` is stamped with the backbone name and the config it was
made under, so a later stage can refuse features made under another set-up.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from .backbones.base import Backbone, BackboneSpec, PatchGrid
from .config import DESCRIBE_KEYS, Config
from .descriptors import (
    color_embedding,
    depth_relief,
    kernel_embedding,
    l2_normalize,
    log_bin,
    patch_colors,
    patch_depths,
    pixel_to_patch_mask,
    resized_shape,
)
from .errors import InputError
from .inputs import DepthSource, ImageSource, load_depth, load_image

log = logging.getLogger(__name__)
RELIEF_FEATURES = 256  # size of the depth-relief embedding (Config.depth_weight)
#: ``Config.crop`` ``object``: each side of the object's box moves out by this fraction of the
#: box's height (top, bottom) or width (left, right) before it is put on the patch grid, so the
#: backbone sees some context around the object
CROP_MARGIN = 0.1


@dataclass(frozen=True)
class CropBox:
    """A window of a full image's patch grid that the backbone saw instead of the whole image.

    Patch ``(i, j)`` of the window's own grid is patch ``(i + row0, j + col0)`` of the full grid
    (the same centres: the window starts at pixel ``(row0 * stride, col0 * stride)`` of the
    resized image and ends where its last patch does).

    Attributes:
        row0, col0: the window's first patch in the full grid.
        rows, cols: the window's grid shape (each >= 1).
    """

    row0: int
    col0: int
    rows: int
    cols: int

    def check(self, grid: PatchGrid) -> None:
        """ValueError unless the window lies inside ``grid`` (the full image's) and holds a patch."""
        if self.rows < 1 or self.cols < 1 or self.row0 < 0 or self.col0 < 0:
            raise ValueError(f"crop box {self.to_list()} is empty or starts before the grid")
        if self.row0 + self.rows > grid.rows or self.col0 + self.cols > grid.cols:
            raise ValueError(f"crop box {self.to_list()} leaves the {grid.rows}x{grid.cols} patch grid")

    def input_window(self, grid: PatchGrid) -> tuple[int, int, int, int]:
        """``(y0, y1, x0, x1)`` of the window in the resized image (pixels, end exclusive)."""
        s, p = grid.stride, grid.patch
        return (
            self.row0 * s,
            (self.row0 + self.rows - 1) * s + p,
            self.col0 * s,
            (self.col0 + self.cols - 1) * s + p,
        )

    def pixel_window(self, grid: PatchGrid, size: tuple[int, int]) -> tuple[int, int, int, int]:
        """``(y0, y1, x0, x1)`` of the window in the original ``size = (H, W)`` image (pixels,
        end exclusive, rounded outwards)."""
        y0, y1, x0, x1 = self.input_window(grid)
        H, W = size
        Hr, Wr = grid.input_size
        return (
            max(0, (y0 * H) // Hr),
            min(H, -((-y1 * H) // Hr)),
            max(0, (x0 * W) // Wr),
            min(W, -((-x1 * W) // Wr)),
        )

    def inside(self, grid: PatchGrid) -> torch.Tensor:
        """``(grid.n,)`` bool: the full grid's patches inside the window (row-major, as the
        window's own patches are ordered)."""
        m = torch.zeros(grid.rows, grid.cols, dtype=torch.bool)
        m[self.row0 : self.row0 + self.rows, self.col0 : self.col0 + self.cols] = True
        return m.reshape(-1)

    def to_list(self) -> list[int]:
        """``[row0, col0, rows, cols]`` (JSON, cache keys)."""
        return [self.row0, self.col0, self.rows, self.cols]

    @staticmethod
    def from_list(v: Sequence[int]) -> CropBox:
        if len(v) != 4 or not all(isinstance(x, int) and not isinstance(x, bool) for x in v):
            raise ValueError(f"a crop box is [row0, col0, rows, cols] integers, got {v!r}")
        return CropBox(*(int(x) for x in v))

    def to_dict(self, grid: PatchGrid, size: tuple[int, int]) -> dict[str, Any]:
        """What provenance records: the window in patches, in resized-image and original pixels."""
        return {
            "patches": self.to_list(),
            "grid": [grid.rows, grid.cols],
            "input_window": list(self.input_window(grid)),
            "pixel_window": list(self.pixel_window(grid, size)),
            "fraction": round(self.rows * self.cols / grid.n, 6),
        }


def full_grid(size: tuple[int, int], backbone: Backbone, config: Config) -> PatchGrid:
    """The patch grid :func:`describe` puts an image of ``size = (H, W)`` on (resized to
    ``config.load_size``, the backbone's patch and stride)."""
    Hr, Wr = resized_shape(size[0], size[1], config.load_size)
    return PatchGrid.for_image(Hr, Wr, int(backbone.patch_size), int(backbone.stride))


def crop_box(mask: np.ndarray, grid: PatchGrid, margin: float = CROP_MARGIN) -> CropBox | None:
    """The window of ``grid`` a crop around ``mask`` takes: the mask's bounding box, each side
    moved out by ``margin`` of the box's side, clipped to the image, then every patch that
    overlaps it (and every patch :func:`~affcorrs.descriptors.pixel_to_patch_mask` gives the
    mask), at least one patch.

    Args:
        mask: ``(H, W)`` bool at the original image's resolution.
        grid: the full image's patch grid (:func:`full_grid`).

    Returns:
        The CropBox, or None when ``mask`` is empty (nothing to crop around).
    """
    m = np.asarray(mask, dtype=bool)
    if m.ndim != 2:
        raise ValueError(f"a crop mask is (H, W), got shape {m.shape}")
    rows, cols = np.flatnonzero(m.any(1)), np.flatnonzero(m.any(0))
    if len(rows) == 0:
        return None
    H, W = m.shape
    Hr, Wr = grid.input_size
    s, p = grid.stride, grid.patch

    def span(lo: int, hi: int, size: int, size_r: int, n: int) -> tuple[int, int]:
        """Patch range ``[first, last]`` overlapping pixels ``[lo, hi)`` grown by the margin."""
        grow = margin * (hi - lo)
        a = max(0.0, lo - grow) * size_r / size
        b = min(float(size), hi + grow) * size_r / size
        first = max(0, math.floor((a - p) / s) + 1)  # first patch with i*s + p > a
        last = min(n - 1, math.ceil(b / s) - 1)  # last patch with i*s < b
        first = min(first, n - 1)
        return first, max(first, last)

    r0, r1 = span(int(rows[0]), int(rows[-1]) + 1, H, Hr, grid.rows)
    c0, c1 = span(int(cols[0]), int(cols[-1]) + 1, W, Wr, grid.cols)
    on = pixel_to_patch_mask(torch.from_numpy(m), grid).reshape(grid.rows, grid.cols)
    if bool(on.any()):
        pr, pc = torch.nonzero(on.any(1)).reshape(-1), torch.nonzero(on.any(0)).reshape(-1)
        r0, r1 = min(r0, int(pr[0])), max(r1, int(pr[-1]))
        c0, c1 = min(c0, int(pc[0])), max(c1, int(pc[-1]))
    return CropBox(r0, c0, r1 - r0 + 1, c1 - c0 + 1)


@dataclass
class ImageFeatures:
    """Dense descriptors of one image.

    Attributes:
        image: ``(H, W, 3)`` uint8 RGB at the original resolution.
        grid: the patch grid (of the resized image).
        desc: ``(N, D)`` float32 unit-norm part descriptors (N = grid.n).
        saliency: ``(N,)`` float32 in [0, 1], or None (backbone without saliency).
        keypoint_desc: ``(N, D_k)`` unit-norm keypoint descriptors, or None.
        seconds: time of the forward pass and the binning.
        has_depth_cue: ``desc`` carries a depth-relief block made from a depth image.
        backbone: the registry name of the backbone that made them.
        config: the config they were made under (only :data:`DESCRIBE_KEYS` matter).
        cls: ``(D_c,)`` float32 unit-norm class token of the whole image (a ViT's, when
            :func:`describe` was asked for it), or None.
        crop: the window of ``grid`` the backbone saw (``Config.crop`` ``object``), or None
            (the whole image).  Patches outside it are background: their ``desc`` and
            ``keypoint_desc`` rows are zero (every cue block too) and their saliency 0; the
            pipeline never clusters them as foreground nor matches against them.
    """

    image: np.ndarray
    grid: PatchGrid
    desc: torch.Tensor
    saliency: torch.Tensor | None
    keypoint_desc: torch.Tensor | None
    seconds: dict[str, float] = field(default_factory=dict)
    has_depth_cue: bool = False
    backbone: str = ""
    config: Config | None = None
    cls: torch.Tensor | None = None
    crop: CropBox | None = None

    @property
    def inside(self) -> torch.Tensor | None:
        """``(N,)`` bool: the patches the backbone saw (:attr:`crop`), or None (all of them)."""
        return None if self.crop is None else self.crop.inside(self.grid)

    @property
    def size(self) -> tuple[int, int]:
        return (int(self.image.shape[0]), int(self.image.shape[1]))

    def check_made_by(self, backbone: str, config: Config, what: str = "these features") -> None:
        """Raise InputError unless these features were made by ``backbone`` under ``config``'s
        descriptor settings (:data:`affcorrs.config.DESCRIBE_KEYS`)."""
        if self.backbone != backbone:
            raise InputError(
                f"{what} were computed with backbone {self.backbone or '(unknown)'!r}, not {backbone!r}",
                "describe the image with the model that uses it",
            )
        diff = [] if self.config is None else self.config.differing(config, DESCRIBE_KEYS)
        if self.config is None or diff:
            raise InputError(
                f"{what} were computed under other descriptor settings "
                f"({', '.join(diff) if diff else 'unknown config'})",
                "describe the image with the model that uses it",
            )


def describe(
    backbone: Backbone,
    spec: BackboneSpec,
    config: Config,
    image: ImageSource,
    *,
    depth: DepthSource | None = None,
    keypoints: bool = False,
    saliency: bool | None = None,
    name: str = "image",
    cls: bool = False,
    crop: CropBox | None = None,
) -> ImageFeatures:
    """Descriptors (and saliency) of one image, from one backbone pass.

    Args:
        backbone, spec: the network and its registry entry.
        config: the descriptor settings (:data:`~affcorrs.config.DESCRIBE_KEYS`).
        image: path, PIL image or ``(H, W, 3)`` uint8.
        depth: optional ``(H, W)`` depth for the depth-relief cue, in metres or as read by
            :func:`affcorrs.inputs.load_depth` (a 16-bit PNG path or an integer array in mm) (``depth_weight > 0``); without it that cue's block is zero.
        keypoints: also compute the keypoint-layer descriptors.
        saliency: compute the backbone's saliency (default: when it has one and
            ``config.foreground`` is ``saliency``).
        name: how errors name the image.
        cls: also keep the backbone's class token (``ImageFeatures.cls``; a backbone without
            one, :attr:`~affcorrs.backbones.base.BackboneSpec.has_cls`, is an error).
        crop: the window of the full image's patch grid (:func:`full_grid`, :func:`crop_box`) the
            backbone sees, or None (the whole image).  The image is resized to ``load_size``
            first (the same scale), then cut to the window; the window's descriptors are
            painted back at their places in the full grid (``ImageFeatures.crop``).  With
            ``flip_average`` the window is mirrored (not the whole image); a class token is the
            window's.

    Returns:
        ImageFeatures stamped with ``spec.name`` and ``config``.
    """
    return describe_many(
        backbone,
        spec,
        config,
        [image],
        depths=[depth],
        keypoints=keypoints,
        saliency=saliency,
        names=[name],
        cls=cls,
        crops=[crop],
    )[0]


def describe_many(
    backbone: Backbone,
    spec: BackboneSpec,
    config: Config,
    images: Sequence[Any],
    *,
    depths: Sequence[Any] | None = None,
    keypoints: bool = False,
    saliency: bool | None = None,
    names: Sequence[str] | None = None,
    batch_size: int = 4,
    cls: bool = False,
    crops: Sequence[CropBox | None] | None = None,
) -> list[ImageFeatures]:
    """:func:`describe` of several images, batched through the backbone.

    Images whose resized shapes agree go through the backbone together, ``batch_size``
    at a time (a backbone without ``extract_batch`` takes them one by one); every other
    step is per image.  The features are those :func:`describe` gives each image (the
    tests check it, value for value); each image's ``seconds["backbone"]`` is its share of
    its batch's time.

    Args:
        images: N paths, PIL images or ``(H, W, 3)`` uint8 arrays.
        depths: None, or N depths (each None, metres or a :func:`affcorrs.inputs.load_depth` source).
        names: N names for error messages (default ``image 1`` ...).
        batch_size: most images per backbone pass (>= 1); memory grows with it.
        cls: also keep each image's class token (as :func:`describe`).
        crops: None, or N crop windows (each None or a :class:`CropBox`, as :func:`describe`'s
            ``crop``); crops of one shape batch together.

    Returns:
        N ImageFeatures, in the order of ``images``.
    """
    cfg = config
    n = len(images)
    depths = [None] * n if depths is None else list(depths)
    names = [f"image {i + 1}" for i in range(n)] if names is None else list(names)
    crops = [None] * n if crops is None else list(crops)
    if len(depths) != n or len(names) != n or len(crops) != n:
        raise ValueError(
            f"describe_many: {n} images but {len(depths)} depths, {len(names)} names and {len(crops)} crops"
        )
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    if cls and not spec.has_cls:
        raise InputError(
            f"backbone {spec.name} has no class token",
            "use the pooled descriptor, or a ViT backbone (dinov2_vits14_focus)",
        )
    # the saliency is computed when the config uses it (or when asked for explicitly)
    want_sal = spec.has_saliency and (cfg.foreground == "saliency" if saliency is None else saliency)
    layers = [cfg.layer, *cfg.extra_layers]
    if keypoints and cfg.keypoint_layer not in layers:
        layers.append(cfg.keypoint_layer)
    imgs: list[np.ndarray] = []
    grids: list[PatchGrid | None] = []
    pending: dict[tuple[int, int], list[tuple[int, torch.Tensor]]] = {}
    results: list[ImageFeatures | None] = [None] * n

    def run(batch: list[tuple[int, torch.Tensor]], t0: float) -> None:
        outs = _extract(backbone, spec, cfg, torch.stack([x for _, x in batch]), tuple(layers), want_sal, cls)
        share = (time.perf_counter() - t0) / len(batch)
        for (i, _), out in zip(batch, outs):
            results[i] = _assemble(out, imgs[i], depths[i], cfg, spec, keypoints, names[i], share, crops[i], grids[i])

    for i, image in enumerate(images):
        img = load_image(image, name=names[i], max_pixels=cfg.max_pixels)
        imgs.append(img)
        t0 = time.perf_counter()
        x = _backbone_input(img, cfg)
        grids.append(None)
        box = crops[i]
        if box is not None:  # the full image's grid, then its window (the same scale, the same patches)
            grid = PatchGrid.for_image(
                int(x.shape[-2]), int(x.shape[-1]), int(backbone.patch_size), int(backbone.stride)
            )
            box.check(grid)
            y0, y1, x0, x1 = box.input_window(grid)
            x = x[:, y0:y1, x0:x1].contiguous()
            grids[i] = grid
        shape = (int(x.shape[-2]), int(x.shape[-1]))
        group = pending.setdefault(shape, [])
        group.append((i, x))
        if len(group) == batch_size:
            run(pending.pop(shape), t0)
    for group in pending.values():
        run(group, time.perf_counter())
    done = [r for r in results if r is not None]
    assert len(done) == n  # every image went into one group and every group was run: no slot is None
    return done


def _backbone_input(img: np.ndarray, cfg: Config) -> torch.Tensor:
    """``(3, Hr, Wr)`` float32 in [0, 1]: ``img`` resized so its shorter side is ``load_size``."""
    Hr, Wr = resized_shape(img.shape[0], img.shape[1], cfg.load_size)
    x = torch.from_numpy(img).permute(2, 0, 1).float().div_(255)[None]
    return F.interpolate(x, size=(Hr, Wr), mode="bilinear", align_corners=False, antialias=True)[0]


def _extract(
    backbone: Backbone,
    spec: BackboneSpec,
    cfg: Config,
    xs: torch.Tensor,
    layers: tuple[int, ...],
    want_sal: bool,
    cls: bool = False,
) -> list[Any]:
    """The backbone's outputs for ``(B, 3, H, W)`` ``xs`` (mirror-averaged with ``flip_average``)."""
    kw: dict[str, Any] = {"saliency_heads": cfg.saliency_heads} if spec.has_saliency else {}
    if cls:  # only backbones with a class token take the keyword (describe_many checked has_cls)
        kw["cls"] = True
    batched = getattr(backbone, "extract_batch", None)

    def run(t: torch.Tensor) -> list[Any]:
        if batched is not None and len(t) > 1:
            return batched(t, layers=layers, facet=cfg.facet, saliency=want_sal, **kw)
        return [backbone.extract(x, layers=layers, facet=cfg.facet, saliency=want_sal, **kw) for x in t]

    outs = run(xs)
    if cfg.flip_average:
        outs = [mirror_average(o, m) for o, m in zip(outs, run(xs.flip(-1)))]
    return outs


def _assemble(
    out: Any,
    img: np.ndarray,
    depth: Any,
    cfg: Config,
    spec: BackboneSpec,
    keypoints: bool,
    name: str,
    backbone_seconds: float,
    crop: CropBox | None = None,
    full: PatchGrid | None = None,
) -> ImageFeatures:
    """ImageFeatures of one image from its backbone output: descriptors, cues, keypoint layer;
    with ``crop`` (the output is of that window of the ``full`` grid) painted back onto ``full``."""
    t1 = time.perf_counter()
    H0, W0 = img.shape[:2]
    grid = out.grid
    inside = None
    if crop is not None:
        assert full is not None  # describe_many makes the full grid of every cropped image
        if grid.shape != (crop.rows, crop.cols) or (grid.patch, grid.stride) != (full.patch, full.stride):
            raise ValueError(
                f"the backbone gave a {grid.rows}x{grid.cols} grid for the {crop.rows}x{crop.cols} crop window"
            )
        grid, inside = full, crop.inside(full)
    # the descriptors of the patches the backbone saw (all of them without a crop)
    layer_desc = combine_layers([out.maps[cfg.layer], *(out.maps[l] for l in cfg.extra_layers)], log_binned=cfg.log_bin)
    color_z = color_cue(img, grid, cfg) if cfg.color_weight > 0 else None
    relief_z = relief_embedding(depth, grid, (H0, W0), cfg, name) if cfg.depth_weight > 0 else None
    if inside is not None:  # the cues are of the full grid (the relief's neighbourhood spans it): keep the seen rows
        color_z = None if color_z is None else color_z[inside]
        relief_z = None if relief_z is None else relief_z[inside]
    desc = paint(with_cues(layer_desc, color_z, relief_z, cfg), inside)
    kp = None
    if keypoints:  # keypoints match on the keypoint layer alone (no cue blocks)
        same = cfg.keypoint_layer == cfg.layer and not cfg.extra_layers
        kp = paint(
            layer_desc if same else combine_layers([out.maps[cfg.keypoint_layer]], log_binned=cfg.log_bin), inside
        )
    t2 = time.perf_counter()
    sal = paint(out.saliency.reshape(-1, 1), inside)[:, 0] if out.saliency is not None else None
    return ImageFeatures(
        img,
        grid,
        desc,
        sal,
        kp,
        {"backbone": backbone_seconds, "descriptors": t2 - t1},
        has_depth_cue=cfg.depth_weight > 0 and depth is not None,
        backbone=spec.name,
        config=cfg,
        cls=None if out.cls is None else l2_normalize(out.cls.reshape(1, -1).float(), inplace=False)[0],
        crop=crop,
    )


def paint(rows: torch.Tensor, inside: torch.Tensor | None) -> torch.Tensor:
    """``(n, D)`` rows of a crop window's patches at their places among the full grid's ``N``
    patches (``inside``: ``(N,)`` bool with ``n`` True, :meth:`CropBox.inside`), zeros elsewhere;
    ``rows`` itself when ``inside`` is None."""
    if inside is None:
        return rows
    out = rows.new_zeros(len(inside), rows.shape[1])
    out[inside] = rows
    return out


def mirror_average(out: Any, mirrored: Any) -> Any:
    """``Config.flip_average``: each ``(h, w, D)`` layer map (and the saliency) averaged with
    the mirrored image's, mirrored back along the width, so that what a descriptor says of
    left and right is symmetric (the positional bias the paper's Limitations name).

    The two grids coincide up to the sub-stride margin the patch grid leaves at the right
    edge.  Returns a BackboneOutput like ``out``.
    """
    import dataclasses

    if mirrored.grid.shape != out.grid.shape:
        raise ValueError(f"mirrored grid {mirrored.grid.shape} differs from {out.grid.shape}")
    maps = {k: (v + mirrored.maps[k].flip(1)) / 2 for k, v in out.maps.items()}
    sal = out.saliency
    if sal is not None and mirrored.saliency is not None:
        sal = (sal + mirrored.saliency.flip(-1)) / 2
    cls = out.cls
    if cls is not None and mirrored.cls is not None:  # one token per image: no flip
        cls = (cls + mirrored.cls) / 2
    return dataclasses.replace(out, maps=maps, saliency=sal, cls=cls)


def with_cues(
    layer_desc: torch.Tensor, color_z: torch.Tensor | None, relief_z: torch.Tensor | None, config: Config
) -> torch.Tensor:
    """The part descriptors: the layer descriptors with the colour, then the depth-relief
    cue appended (:func:`append_cue`) at ``config``'s weights; a weight of 0 leaves its cue out.

    Args:
        layer_desc: ``(N, D)`` unit-norm layer descriptors.
        color_z: ``(N, E_c)`` colour embedding (needed when ``color_weight > 0``).
        relief_z: ``(N, 256)`` relief embedding (needed when ``depth_weight > 0``).

    Returns:
        ``(N, D [+ E_c] [+ 256])`` unit-norm.
    """
    blocks = []
    for z, weight, what in ((color_z, config.color_weight, "colour"), (relief_z, config.depth_weight, "depth")):
        if weight > 0:
            if z is None:
                raise ValueError(f"the {what} cue has weight {weight} but no embedding was given")
            if z.shape[0] != layer_desc.shape[0]:
                raise ValueError(f"the {what} cue has {z.shape[0]} rows for {layer_desc.shape[0]} descriptors")
            blocks.append((z, weight))
    if not blocks:
        return layer_desc
    # append_cue block by block, written into one buffer: the same values (each normalisation
    # runs on the leading columns, as append_cue's on its concatenation) without a copy per cue
    n, end = layer_desc.shape
    out = layer_desc.new_empty(n, end + sum(int(z.shape[1]) for z, _ in blocks))
    out[:, :end] = layer_desc
    for z, weight in blocks:
        torch.mul(z, weight, out=out[:, end : end + z.shape[1]])
        end += int(z.shape[1])
        l2_normalize(out[:, :end], inplace=True)
    return out


def color_cue(image: np.ndarray, grid: PatchGrid, config: Config) -> torch.Tensor:
    """``(grid.n, E_c)`` colour embedding of ``(H, W, 3)`` uint8 ``image`` on ``grid``, exactly as
    :func:`describe` makes it (the image resized to ``config.load_size`` first)."""
    # a read-only array (e.g. a cached image) is copied: torch.from_numpy warns on it
    x = torch.from_numpy(image if image.flags.writeable else image.copy()).permute(2, 0, 1).float().div_(255)[None]
    size = resized_shape(image.shape[0], image.shape[1], config.load_size)
    x = F.interpolate(x, size=size, mode="bilinear", align_corners=False, antialias=True)[0]
    return color_embedding(patch_colors(x, grid), config.color_sigma, seed=config.seed)


def relief_embedding(
    depth: Any, grid: PatchGrid, size: tuple[int, int], config: Config, name: str = "image"
) -> torch.Tensor:
    """``(grid.n, 256)`` embedding of the depth relief (:func:`affcorrs.descriptors.depth_relief`).

    Zero rows without depth, and for patches with less than half their pixels valid.

    Args:
        depth: ``(H, W)`` depth of the original image (metres, or a 16-bit PNG path / integer array
            in mm: :func:`affcorrs.inputs.load_depth`), or None.
        grid: the patch grid of the resized image.
        size: ``(H, W)`` of the original image (the depth must have it).
    """
    if depth is None:
        log.info("%s has no depth: the depth cue (depth_weight %g) is off for it", name, config.depth_weight)
        return torch.zeros(grid.n, RELIEF_FEATURES)
    z = torch.from_numpy(load_depth(depth, size, name=f"depth of the {name}"))
    z = F.interpolate(z[None, None], size=grid.input_size, mode="nearest")[0, 0]  # nearest: keeps holes at 0
    mm, valid = patch_depths(z, grid)
    relief = depth_relief(mm, valid, grid.shape, config.relief_scale)
    return kernel_embedding(relief[:, None], config.depth_sigma, RELIEF_FEATURES, seed=config.seed) * valid[:, None]


def combine_layers(maps: Sequence[torch.Tensor], log_binned: bool) -> torch.Tensor:
    """One descriptor per patch from one or more ``(h, w, D_i)`` layer maps.

    Each map is optionally log-binned, L2-normalised, and the maps are concatenated
    with equal weight, then normalised again.  Returns ``(h*w, sum D)`` unit-norm.
    """
    if len(maps) == 1:
        m = maps[0]
        h, w, _ = m.shape
        mm = log_bin(m).reshape(h * w, -1) if log_binned else m.reshape(h * w, -1).clone()
        return l2_normalize(mm, inplace=True).contiguous()
    # each map normalised in its own columns of one buffer, then the whole row: the values of
    # normalising each map and their concatenation, without the per-map copies
    h, w, _ = maps[0].shape
    if any(tuple(m.shape[:2]) != (h, w) for m in maps):
        raise ValueError(f"layer maps on different grids: {[tuple(m.shape[:2]) for m in maps]}")
    binned = [log_bin(m) if log_binned else m for m in maps]
    out = binned[0].new_empty(h * w, sum(int(m.shape[2]) for m in binned))
    start = 0
    for m in binned:
        block = out[:, start : start + m.shape[2]]
        block.view(h, w, m.shape[2]).copy_(m)
        l2_normalize(block, inplace=True)
        start += int(m.shape[2])
    return l2_normalize(out, inplace=True)


def append_cue(desc: torch.Tensor, z: torch.Tensor, weight: float) -> torch.Tensor:
    """Unit-norm ``[desc, weight * z]``: how the colour and depth cues join the descriptor.

    With unit-norm ``desc`` and ``z`` a unit-norm kernel embedding
    (:func:`affcorrs.descriptors.kernel_embedding`), the cosine of two such descriptors is
    ``(cos_desc + weight^2 k) / (1 + weight^2)``; a zero ``z`` (a cue missing for this
    image) leaves ``desc`` as it is.

    Args:
        desc: ``(N, D)`` unit-norm descriptors.
        z: ``(N, E)`` unit-norm (or zero) rows.

    Returns:
        ``(N, D + E)`` unit-norm.
    """
    return l2_normalize(torch.cat([desc, z * weight], dim=1), inplace=True)
