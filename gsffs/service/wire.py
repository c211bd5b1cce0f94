"""The service's wire format, shared by the server and :mod:`gsffs.client` (numpy and Pillow
only: no Ray, no web framework, so a client installs neither).

``POST /scenes/{id}/localize`` takes one JSON object (``application/json``)::

    {
      "name": "db/img001.jpg",                  # optional, echoed back (<= 256 chars)
      "camera": {"fx": .., "fy": .., "cx": .., "cy": .., "width": W, "height": H},
      "num_classes": K,                         # the scene's class count (a check)
      "labels": {"coarse": "<base64 PNG>", "fine": "<base64 PNG>"},
      "initial_poses": [[qw, qx, qy, qz, tx, ty, tz], ...],   # optional: skip retrieval
      "descriptor": [..],                       # optional: retrieval descriptor, 5 K floats
      "nets": "<etag of the client nets>"       # optional: 409 if the scene's nets changed
    }

``camera`` is pinhole at the scene's working resolution (native size / the bundle's
``downscale``), COLMAP pixel convention (the top-left pixel's center is (0.5, 0.5)). Each
label map is a single-channel PNG of class indices (8-bit for K < 256, else 16-bit; the value
K marks a pixel the client masked, e.g. sky or a passer-by, which localization leaves out): the
``fine`` map is H x W, the ``coarse`` one ceil(H / s) x ceil(W / s) for the nets' coarse
stride s. A colour image anywhere in a request is refused. Poses are world-to-camera in the
hloc convention (the quaternion w first, OpenCV axes), as pose files.

The answer (200)::

    {"scene": id, "name": .., "pose": [qw, qx, qy, qz, tx, ty, tz], "status": "ok" |
     "not_converged: ..." | "stalled" | "diverged: ...",
     "loss": final, "initial_loss": .., "starts": n, "levels": [..],
     "confidence": label agreement in [0, 1], "probe": {..} | null (refine.Probe.as_dict),
     "retrieved_views": [mapping view indices that seeded it] | null (the request's starts),
     "timing": {"refine_s": .., "replica_s": .., "server_s": .., "attempts": 1}}

Errors are ``{"error": "what is wrong", "field": "camera.fx" | null}`` with 401 / 403
(token), 404 (scene), 409 (nets changed), 413 (too large), 415 (not JSON), 422 (the field
named), 503 (no replica could answer in time: retry after ``Retry-After`` seconds).

``GET /scenes/{id}/client`` answers the client bundle: a safetensors file of the query-side
nets (``encoders.*``) whose gsffs metadata (kind :data:`BUNDLE_KIND`) holds the encoder
config, levels, class count, coarse stride, working downscale and :data:`CONVENTIONS`; its
``ETag`` is :func:`bundle_digest` of its contents (not of the file's bytes: safetensors may
order its header differently from one write to the next). No tensor of the scene's
appearance is ever in it.
"""

from __future__ import annotations

import base64
import binascii
import hashlib
import io
import json
from dataclasses import dataclass

import numpy as np

from gsffs.errors import InputError
from gsffs.geometry.camera import PinholeCamera

# gsffs.localize.query.IGNORE_LABEL (a masked pixel), repeated: this module imports no torch.
IGNORE_LABEL = -1

WIRE_VERSION = 1
BUNDLE_KIND = "gsffs.client_bundle"
MAX_NAME_CHARS = 256
CONVENTIONS = {
    "pose": "world-to-camera, hloc: qw qx qy qz tx ty tz, OpenCV axes (x right, y down, z ahead)",
    "pixels": "COLMAP: the center of the top-left pixel is (0.5, 0.5)",
    "resolution": "native image size / downscale, rounded; intrinsics scaled to it",
    "labels": "per level, argmax of the segmentation head; PNG, 8-bit if K <= 256 else 16-bit",
    "coarse": "the coarse map is ceil(H / coarse_stride) x ceil(W / coarse_stride)",
}
# A request's top-level fields (anything else, an image above all, is refused).
REQUEST_FIELDS = ("name", "camera", "num_classes", "labels", "initial_poses", "descriptor", "nets")


class WireError(InputError):
    """A request that breaks the wire format; ``field`` names where (e.g. ``labels.fine``)."""

    def __init__(self, field: str | None, problem: str) -> None:
        super().__init__(f"{field}: {problem}" if field else problem)
        self.field = field
        self.problem = problem


def bundle_digest(tensors: dict, meta: dict) -> str:
    """sha256 of a client bundle's contents: canonical JSON of the metadata, then each
    tensor's name, dtype, shape and bytes in name order (the same for every write)."""
    h = hashlib.sha256(json.dumps(meta, sort_keys=True, separators=(",", ":")).encode())
    for name in sorted(tensors):
        a = np.ascontiguousarray(tensors[name].numpy())
        h.update(f"\n{name} {a.dtype.str} {list(a.shape)}\n".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def encode_label_map(labels: np.ndarray, num_classes: int) -> str:
    """A [h, w] map of class indices (``IGNORE_LABEL`` where masked) as base64 PNG (8-bit for
    K < 256, else 16-bit), masked pixels as the value K."""
    from PIL import Image

    m = np.asarray(labels)
    if m.ndim != 2 or m.dtype.kind not in "iu":
        raise InputError(f"a label map must be a 2D integer array, got {m.dtype} {m.shape}")
    if m.size and (int(m.min()) < IGNORE_LABEL or int(m.max()) >= num_classes):
        raise InputError(
            f"a label map holds labels outside [0, {num_classes}) (or {IGNORE_LABEL}: masked)"
        )
    if num_classes >= 65536:
        raise InputError(f"{num_classes} classes do not fit a 16-bit PNG")
    m = np.where(m == IGNORE_LABEL, num_classes, m)
    dtype = np.uint8 if num_classes < 256 else np.uint16
    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(m.astype(dtype))).save(buf, format="PNG")
    return base64.b64encode(buf.getvalue()).decode("ascii")


def decode_label_map(text: str, num_classes: int, shape: tuple[int, int], field: str) -> np.ndarray:
    """The [h, w] int64 map of a base64 PNG, checked: single channel, ``shape`` (read from the
    PNG header before any pixel is decoded), labels in [0, num_classes], the value
    num_classes read as ``IGNORE_LABEL`` (masked)."""
    from PIL import Image, UnidentifiedImageError

    try:
        raw = base64.b64decode(text, validate=True)
    except (binascii.Error, ValueError):
        raise WireError(field, "not valid base64") from None
    try:
        im = Image.open(io.BytesIO(raw), formats=["PNG"])
    except (UnidentifiedImageError, OSError):
        raise WireError(field, "not a PNG image (a label map is a PNG of class indices)") from None
    if im.mode not in ("L", "I;16", "I;16B", "I"):
        raise WireError(
            field,
            f"a {im.mode} image: a label map is one channel of class indices, and images "
            "are refused (the client computes the label maps; send those)",
        )
    h, w = shape
    if im.size != (w, h):
        raise WireError(
            field, f"is {im.size[0]}x{im.size[1]}, expected {w}x{h} for this camera and level"
        )
    try:
        m = np.asarray(im).astype(np.int64)
    except (OSError, ValueError) as exc:
        raise WireError(field, f"cannot decode the PNG ({exc})") from None
    if m.size and int(m.max()) > num_classes:
        raise WireError(
            field,
            f"holds label {int(m.max())}, the scene has {num_classes} classes (the value "
            f"{num_classes} marks a masked pixel)",
        )
    return np.where(m == num_classes, IGNORE_LABEL, m)


def level_shape(camera: PinholeCamera, level: str, coarse_stride: int) -> tuple[int, int]:
    """(h, w) of a level's label map for an image of ``camera``."""
    cam = camera.at_stride(coarse_stride) if level == "coarse" else camera
    return cam.height, cam.width


def pose_to_hloc(w2c: np.ndarray) -> list[float]:
    """A 4x4 world-to-camera as [qw, qx, qy, qz, tx, ty, tz] (a pose file line's numbers)."""
    from gsffs.geometry.conventions import matrix_to_quat_wxyz

    w2c = np.asarray(w2c, dtype=np.float64)
    return [float(v) for v in (*matrix_to_quat_wxyz(w2c[:3, :3]), *w2c[:3, 3])]


def pose_from_hloc(values: list[float], field: str) -> np.ndarray:
    """[qw, qx, qy, qz, tx, ty, tz] -> 4x4 world-to-camera; a unit quaternion is required (to
    1e-3, as in pose files)."""
    from gsffs.geometry.conventions import quaternion_rotation

    v = np.asarray(values, dtype=np.float64)
    if v.shape != (7,) or not np.all(np.isfinite(v)):
        raise WireError(field, "a pose is 7 finite numbers: qw qx qy qz tx ty tz")
    try:
        rot = quaternion_rotation(v[:4], None)
    except InputError as exc:
        raise WireError(field, exc.problem) from None
    w2c = np.eye(4)
    w2c[:3, :3], w2c[:3, 3] = rot, v[4:]
    return w2c


def localize_request(
    labels: dict[str, np.ndarray],
    num_classes: int,
    camera: PinholeCamera,
    name: str | None = None,
    initial_poses: list[np.ndarray] | None = None,
    descriptor: np.ndarray | None = None,
    nets: str | None = None,
) -> dict:
    """The JSON body of ``POST /scenes/{id}/localize`` (see the module docstring)."""
    body: dict = {
        "camera": camera.to_dict(),
        "num_classes": int(num_classes),
        "labels": {lv: encode_label_map(m, num_classes) for lv, m in labels.items()},
    }
    if name is not None:
        body["name"] = name
    if initial_poses:
        body["initial_poses"] = [pose_to_hloc(p) for p in initial_poses]
    if descriptor is not None:
        body["descriptor"] = [float(x) for x in np.asarray(descriptor).ravel()]
    if nets is not None:
        body["nets"] = nets
    return body


@dataclass
class LocalizeAnswer:
    """The server's answer to one query."""

    name: str | None
    w2c: np.ndarray  # 4x4 world-to-camera
    status: str
    loss: float | None
    record: dict  # the whole JSON answer (losses per level, timing)


def parse_answer(d: object) -> LocalizeAnswer:
    """Read a 200 answer of ``/localize`` (an InputError if it is not one)."""
    if not isinstance(d, dict) or "pose" not in d or "status" not in d:
        raise InputError(f"not an answer of a gsffs server: {str(d)[:200]}")
    try:
        w2c = pose_from_hloc(d["pose"], "pose")
    except (InputError, TypeError, ValueError):
        raise InputError(f"the server answered a bad pose: {d.get('pose')!r}") from None
    return LocalizeAnswer(d.get("name"), w2c, str(d["status"]), d.get("loss"), d)
