"""The service's request and response bodies (pydantic models: the OpenAPI spec at /openapi.json)."""

from __future__ import annotations

from typing import Annotated, Any, Literal, Optional, Union

from pydantic import BaseModel, ConfigDict, Field, StrictBool, StrictInt

from ..memory import FUSION_RULES, RERANK_RULES, VIEW_SETS, MemorySettings

__all__ = [
    "RLE",
    "BackboneOut",
    "CameraIn",
    "CloudOut",
    "ErrorBody",
    "InlineSupport",
    "MaskIn",
    "PartOut",
    "PresenceOut",
    "RankingOut",
    "RetrieveRequest",
    "RetrieveResponse",
    "RetrievedOut",
    "ScoreArray",
    "SupportHitOut",
    "SupportIn",
    "SupportList",
    "SupportOut",
    "TransferRequest",
    "TransferResponse",
]


class ErrorBody(BaseModel):
    error: str = Field(description="what is wrong, naming the input")
    hint: Optional[str] = Field(None, description="how to fix it")


class RLE(BaseModel):
    """A COCO run-length encoding (column-major, zeros first)."""

    size: list[int] = Field(description="[H, W]")
    counts: Union[str, list[int]]


MaskIn = Union[str, RLE]


class CameraIn(BaseModel):
    model_config = ConfigDict(extra="forbid")
    fx: float
    fy: float
    cx: float
    cy: float
    depth_scale: float = 0.001
    pose: Optional[list[list[float]]] = Field(None, description="4 x 4 camera-to-world, world z up")
    frame_id: Optional[str] = Field(
        None,
        description="the camera's optical frame (z forward, x right, y down): the frame of the skills' poses "
        "without a pose (with one they are in world); default camera_optical_frame",
    )


class InlineSupport(BaseModel):
    model_config = ConfigDict(extra="forbid")
    image: str = Field(description="base64 PNG/JPEG (a data: URL prefix is allowed)")
    parts: dict[str, MaskIn] = Field(description="part name -> mask (base64 PNG, white = part, or COCO RLE)")
    depth: Optional[str] = Field(None, description="base64 16-bit PNG depth in mm")
    skills: dict[str, str] = Field(default_factory=dict, description="part -> skill overrides (grasp, contain, none)")


#: the request fields of ``"support": "auto"``: :class:`~affcorrs.memory.MemorySettings`' options
MEMORY_FIELDS: tuple[str, ...] = ("top_k", "fusion", "views", "rerank", "rerank_n", "views_per_entry", "keep_absent")
#: the largest top_k a request may ask for
MAX_TOP_K = 1000
#: the most part names a request may list
MAX_PARTS = 64

TopK = Annotated[StrictInt, Field(ge=1, le=MAX_TOP_K)]
Fusion = Literal[FUSION_RULES]  # type: ignore[valid-type]
Rerank = Literal[RERANK_RULES]  # type: ignore[valid-type]
Views = Literal[tuple(VIEW_SETS)]  # type: ignore[valid-type]
_AUTO_HELP = ' (with "support": "auto")'


def _memory_help(name: str, auto: bool = True) -> str:
    """A memory field's description: :class:`~affcorrs.memory.MemorySettings`' help and default."""
    return f"{MemorySettings.help(name)}{_AUTO_HELP if auto else ''}; default {MemorySettings.default(name)}"


class TransferRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    support: Union[str, InlineSupport] = Field(
        description='a library support\'s name, "auto" (the library as a memory: the best supports of each '
        "part, retrieved and fused), or an inline support"
    )
    target: str = Field(description="base64 PNG/JPEG target image")
    target_mask: Optional[MaskIn] = Field(None, description="target foreground (default: saliency / image foreground)")
    depth: Optional[str] = Field(
        None,
        description="base64 16-bit PNG depth of the target (mm, or units of "
        "camera.depth_scale); with camera, the parts' skills run",
    )
    camera: Optional[CameraIn] = None
    mask_format: Literal["png", "rle"] = "png"
    scores: bool = Field(False, description="also return each part's score map (heatmap PNG + float32 values)")
    overlay: bool = Field(True, description="return an overlay PNG of the parts on the target")
    cloud: bool = Field(
        False,
        description="also return the parts' labelled point cloud (binary PLY, base64: every valid depth point "
        "of each part found, x y z red green blue object part score, as affcorrs skill's parts.ply); needs "
        "depth and camera",
    )
    parts: Optional[list[str]] = Field(
        None,
        max_length=MAX_PARTS,
        description="the parts to look for" + _AUTO_HELP + "; default every part of the library's positive entries",
    )
    top_k: Optional[TopK] = Field(None, description=_memory_help("top_k"))
    fusion: Optional[Fusion] = Field(None, description=_memory_help("fusion"))
    views: Optional[Views] = Field(None, description=_memory_help("views"))
    rerank: Optional[Rerank] = Field(None, description=_memory_help("rerank"))
    rerank_n: Optional[TopK] = Field(None, description=_memory_help("rerank_n"))
    views_per_entry: Optional[TopK] = Field(None, description=_memory_help("views_per_entry"))
    keep_absent: Optional[StrictBool] = Field(None, description=_memory_help("keep_absent"))

    def memory_settings(self) -> MemorySettings:
        """The request's :class:`~affcorrs.memory.MemorySettings` (the fields left out: the defaults)."""
        return MemorySettings.from_dict({f: getattr(self, f) for f in MEMORY_FIELDS})


class RetrieveRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    target: str = Field(description="base64 PNG/JPEG target image")
    target_mask: Optional[MaskIn] = Field(None, description="target foreground (default: saliency / image foreground)")
    depth: Optional[str] = Field(None, description="base64 16-bit PNG depth of the target (mm)")
    parts: Optional[list[str]] = Field(
        None, max_length=MAX_PARTS, description="the parts; default every part of the library's positive entries"
    )
    top_k: Optional[TopK] = Field(
        None,
        description=f"how many supports per part; default {MemorySettings.default('top_k')}, clamped to the candidates",
    )
    views: Optional[Views] = Field(None, description=_memory_help("views", auto=False))

    def memory_settings(self) -> MemorySettings:
        """The request's :class:`~affcorrs.memory.MemorySettings` (the fields left out: the defaults)."""
        return MemorySettings.from_dict({"top_k": self.top_k, "views": self.views})


class RetrievedOut(BaseModel):
    support: str = Field(description="library support name")
    view: str = Field(description="original or mirror")
    score: float = Field(description="cosine similarity of the global descriptors")


class RankingOut(BaseModel):
    candidates: int = Field(description="views having the part")
    hits: list[RetrievedOut] = Field(description="best first")


class RetrieveResponse(BaseModel):
    parts: dict[str, RankingOut]
    views: list[str]
    warnings: list[str] = Field(default_factory=list)
    seconds: dict[str, float]


class ScoreArray(BaseModel):
    shape: list[int]
    dtype: Literal["float32"] = "float32"
    data: str = Field(description="base64 of the little-endian float32 values, row-major")


class PresenceOut(BaseModel):
    """The evidence of ``present``: the likely-match rule's (affcorrs.scoring.part_presence) and,
    for ``"support": "auto"``, the memory's presence rule (affcorrs.memory.presence)."""

    present: bool
    best_score: float = Field(description="the part's best per-cluster score")
    background_energy: float = Field(description="the threshold it must beat")
    mask_pixels: int = Field(description="pixels in the final mask (before an absent part's mask is emptied)")
    reason: Optional[str] = Field(None, description="why it is not found (None when present)")
    rule: Optional[str] = Field(
        None, description="which rule decided: memory (the backbone's fitted presence rule) or score (likely match)"
    )
    probability: Optional[float] = Field(None, description="the memory rule's probability that the part is there")
    threshold: Optional[float] = Field(None, description="the probability at and above which it is present")
    evidence: Optional[dict[str, float]] = Field(None, description="what the memory rule read (docs/memory.md)")
    kept: Optional[bool] = Field(None, description="an absent part whose mask was kept (keep_absent)")


class SupportHitOut(RetrievedOut):
    weight: float = Field(description="its weight in the fused score map (the weights of a part sum to 1)")


class PartOut(BaseModel):
    fraction: float = Field(description="fraction of the target's pixels in the mask")
    present: bool = Field(True, description="whether the part was found on the target (false: 'not found')")
    presence: Optional[PresenceOut] = Field(None, description="the evidence of present")
    mask_png: Optional[str] = None
    rle: Optional[RLE] = None
    score_max: Optional[float] = None
    heatmap_png: Optional[str] = Field(None, description="score map / score_max, colour-mapped (RGB PNG)")
    scores: Optional[ScoreArray] = None
    skill: Optional[str] = None
    skill_output: Optional[dict[str, Any]] = Field(
        None,
        description="the skill's output; its pose (frame_id, position, orientation x y z w, approach, opening) "
        "is docs/schemas/skill_pose.schema.json",
    )
    skill_error: Optional[str] = None


class CloudOut(BaseModel):
    """The parts' labelled point cloud (:mod:`affcorrs.skills.cloud`)."""

    ply: str = Field(description="base64 of the binary little-endian PLY")
    frame_id: str = Field(description="the frame of x y z: world with camera.pose, else the camera's optical frame")
    points: int
    parts: list[str] = Field(description="the part-name table: parts[i] is part id i (also in the PLY's comments)")


class TransferResponse(BaseModel):
    support: str = Field(description='the support\'s name, "auto" or "(inline)"')
    size: list[int] = Field(description="[H, W] of the target")
    parts: dict[str, PartOut]
    supports: Optional[dict[str, list[SupportHitOut]]] = Field(
        None, description='with "support": "auto": per part the supports fused, best first'
    )
    warnings: list[str] = Field(default_factory=list, description="e.g. top_k clamped to the candidates")
    overlay_png: Optional[str] = None
    cloud: Optional[CloudOut] = Field(None, description="with cloud: true")
    background_energy: float
    seconds: dict[str, float]
    provenance: dict[str, Any]


class SupportIn(BaseModel):
    model_config = ConfigDict(extra="forbid", populate_by_name=True)
    name: str
    image: str = Field(description="base64 PNG/JPEG")
    parts: dict[str, MaskIn]
    class_: Optional[str] = Field(None, alias="class")
    depth: Optional[str] = Field(None, description="base64 16-bit PNG depth in mm")
    camera: Optional[CameraIn] = None
    skills: dict[str, str] = Field(default_factory=dict)
    keypoints: list[list[float]] = Field(default_factory=list)
    notes: str = ""
    replace: bool = False


class SupportOut(BaseModel):
    model_config = ConfigDict(populate_by_name=True)
    name: str
    class_: Optional[str] = Field(None, alias="class")
    parts: dict[str, Optional[str]] = Field(description="part -> bound skill")
    size: list[int]
    has_depth: bool
    has_camera: bool
    keypoints: list[list[float]]
    notes: str
    created: Optional[str]
    updated: Optional[str]


class SupportList(BaseModel):
    supports: list[SupportOut]


class BackboneOut(BaseModel):
    name: str
    description: str
    has_saliency: bool
    loaded: bool
