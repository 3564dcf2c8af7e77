"""The service's request and response bodies (pydantic models: the OpenAPI spec at /openapi.json)."""

from __future__ import annotations

from typing import Any, Literal, Optional, Union

from pydantic import BaseModel, ConfigDict, Field

__all__ = [
    "RLE",
    "BackboneOut",
    "CameraIn",
    "ErrorBody",
    "InlineSupport",
    "MaskIn",
    "PartOut",
    "ScoreArray",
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


class InlineSupport(BaseModel):
    model_config = ConfigDict(extra="forbid")
    image: str = Field(description="base64 PNG/JPEG (a data: URL prefix is allowed)")
    parts: dict[str, MaskIn] = Field(description="part name -> mask (base64 PNG, white = part, or COCO RLE)")
    depth: Optional[str] = Field(None, description="base64 16-bit PNG depth in mm")
    skills: dict[str, str] = Field(default_factory=dict, description="part -> skill overrides (grasp, contain, none)")


class TransferRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    support: Union[str, InlineSupport] = Field(description="a library support's name, or an inline support")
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


class ScoreArray(BaseModel):
    shape: list[int]
    dtype: Literal["float32"] = "float32"
    data: str = Field(description="base64 of the little-endian float32 values, row-major")


class PartOut(BaseModel):
    fraction: float = Field(description="fraction of the target's pixels in the mask")
    mask_png: Optional[str] = None
    rle: Optional[RLE] = None
    score_max: Optional[float] = None
    heatmap_png: Optional[str] = Field(None, description="score map / score_max, colour-mapped (RGB PNG)")
    scores: Optional[ScoreArray] = None
    skill: Optional[str] = None
    skill_output: Optional[dict[str, Any]] = None
    skill_error: Optional[str] = None


class TransferResponse(BaseModel):
    support: str
    size: list[int] = Field(description="[H, W] of the target")
    parts: dict[str, PartOut]
    overlay_png: Optional[str] = None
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
