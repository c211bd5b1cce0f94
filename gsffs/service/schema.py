"""The server's checks of a ``/localize`` request (the format: :mod:`gsffs.service.wire`).

Two stages, both ending in one :class:`~gsffs.service.wire.WireError` that names the field:
the JSON schema (pydantic, strict types, no unknown field: an image sent beside the label maps
is refused by name), then what depends on the scene (:func:`check_request`: levels, map
sizes, class indices, poses, descriptor length). Server side only: the client needs neither
pydantic nor this module.
"""

from __future__ import annotations

from typing import Annotated

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from gsffs.geometry.camera import PinholeCamera
from gsffs.localize.query import QueryLabels
from gsffs.service.deployments import replica_query
from gsffs.service.scenes import SceneFacts
from gsffs.service.wire import (
    MAX_NAME_CHARS,
    WireError,
    decode_label_map,
    level_shape,
    pose_from_hloc,
)

MAX_SIDE = 16384  # pixels per image side
# Field names that mean "an image": the service never takes one, whatever it is called.
IMAGE_FIELDS = ("image", "images", "img", "rgb", "photo", "picture", "jpeg", "jpg", "pixels")

Number = Annotated[float, Field(allow_inf_nan=False)]


class CameraIn(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)

    fx: float = Field(gt=0, allow_inf_nan=False)
    fy: float = Field(gt=0, allow_inf_nan=False)
    cx: float = Field(gt=0, allow_inf_nan=False)
    cy: float = Field(gt=0, allow_inf_nan=False)
    width: int = Field(gt=0, le=MAX_SIDE)
    height: int = Field(gt=0, le=MAX_SIDE)


class LocalizeIn(BaseModel):
    """The JSON object of ``POST /scenes/{id}/localize``."""

    model_config = ConfigDict(extra="forbid", strict=True)

    name: str | None = Field(None, min_length=1, max_length=MAX_NAME_CHARS)
    camera: CameraIn
    num_classes: int = Field(ge=1)
    labels: dict[str, str] = Field(min_length=1, max_length=8)
    initial_poses: list[Annotated[list[Number], Field(min_length=7, max_length=7)]] | None = Field(
        None, min_length=1
    )
    descriptor: list[Number] | None = Field(None, min_length=1, max_length=1 << 16)
    nets: str | None = Field(None, max_length=128)


def _field(loc: tuple) -> str:
    return ".".join(str(part) for part in loc)


def parse_request(body: bytes) -> LocalizeIn:
    """The request's JSON, schema-checked; a WireError names the first bad field (an image
    sent, whatever else is wrong, before anything)."""
    try:
        return LocalizeIn.model_validate_json(body)
    except ValidationError as exc:
        errors = exc.errors(include_input=False, include_url=False)
        images = [
            e
            for e in errors
            if e["type"] == "extra_forbidden" and str(e["loc"][-1]).lower() in IMAGE_FIELDS
        ]
        err = (images or errors)[0]
        where = _field(err["loc"])
        if err["type"] == "json_invalid":
            raise WireError(None, f"the body is not valid JSON ({err['msg']})") from None
        if err["type"] == "model_type" and not err["loc"]:
            raise WireError(None, "the body must be a JSON object") from None
        if err["type"] == "extra_forbidden":
            if str(err["loc"][-1]).lower() in IMAGE_FIELDS:
                raise WireError(
                    where,
                    "images are refused: the client computes the label maps of its image "
                    "(gsffs.client) and sends those",
                ) from None
            raise WireError(where, "unknown field") from None
        if err["type"] == "missing":
            raise WireError(where, "this field is required") from None
        raise WireError(where, err["msg"]) from None


def check_request(req: LocalizeIn, facts: SceneFacts, max_starts: int) -> dict:
    """What the replica localizes: decoded label maps, intrinsics and starts, checked against
    the scene (its levels, class count and coarse stride)."""
    if req.num_classes != facts.num_classes:
        raise WireError(
            "num_classes",
            f"is {req.num_classes}, the scene has {facts.num_classes} classes (are the client "
            "nets of another scene?)",
        )
    c = req.camera
    camera = PinholeCamera(c.fx, c.fy, c.cx, c.cy, c.width, c.height)
    for lv in req.labels:
        if lv not in facts.levels:
            raise WireError(f"labels.{lv}", f"the scene has no such level (it has {facts.levels})")
    labels = {}
    for lv in facts.levels:
        if lv not in req.labels:
            raise WireError(f"labels.{lv}", "this level's label map is missing")
        shape = level_shape(camera, lv, facts.coarse_stride)
        labels[lv] = decode_label_map(req.labels[lv], facts.num_classes, shape, f"labels.{lv}")
    starts = None
    if req.initial_poses is not None:
        if req.descriptor is not None:
            raise WireError("descriptor", "give initial_poses or a descriptor, not both")
        if len(req.initial_poses) > max_starts:
            raise WireError("initial_poses", f"at most {max_starts} poses")
        starts = [pose_from_hloc(p, f"initial_poses.{i}") for i, p in enumerate(req.initial_poses)]
    descriptor = None
    if req.descriptor is not None:
        if len(req.descriptor) != facts.descriptor_dim:
            raise WireError(
                "descriptor",
                f"has {len(req.descriptor)} values, this scene's descriptors have "
                f"{facts.descriptor_dim}",
            )
        descriptor = np.asarray(req.descriptor, dtype=np.float32)
    q = QueryLabels(labels, camera.width, camera.height, facts.num_classes, camera, req.name)
    return replica_query(q, camera, starts, descriptor)
