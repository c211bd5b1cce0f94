"""The embedded default scene: a small furnished room, ray-cast by gsffs itself.

No download: a box-shaped room (4 x 5 x 2.6 m) with procedurally textured walls, floor and
ceiling, a table, boxes and balls, rendered by an analytic ray caster into RGB and metric depth
along a closed camera loop. Every ``query_every``-th frame is a query, so queries lie between
mapping views. Deterministic from a seed: the seed changes every texture; with ``vary`` it
also draws the furniture (table, crates, shelf, balls: where, how big, how many), the wall
materials, the object colours and the light (position, strength, colour), so that a family of
rooms differs in layout and lighting as well as texture (the privacy audit's attacker corpus).

It is written as a nerfstudio-style ``transforms.json`` (camera-to-world, OpenGL axes) with
per-frame ``depth_file_path`` (uint16 millimetres) and the split files, so it loads through
the ordinary NeRF reader; like a NeRF capture it has no SfM points (gsffs triangulates them).
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from gsffs.atomic import write_png_atomic, write_text_atomic
from gsffs.configs import Profiles
from gsffs.geometry.conventions import invert_pose, w2c_opencv_to_c2w_opengl

ROOM_MIN = np.array([-2.0, -2.5, 0.0])
ROOM_MAX = np.array([2.0, 2.5, 2.6])
LIGHT = np.array([0.4, -0.6, 2.3])


@dataclass(frozen=True)
class RoomConfig:
    width: int = 160
    height: int = 120
    n_views: int = 48
    query_every: int = 4
    fov_deg: float = 70.0
    seed: int = 0
    vary: bool = False  # the seed also draws furniture, wall materials, colours and light


# The sizes the embedded runs use; each goes with the training profile "room-<size>"
# (gsffs.train.config).
ROOMS: Profiles[RoomConfig] = Profiles("room size")
ROOMS.register("full", "160x120, 48 views (gsffs demo)")(RoomConfig)
ROOMS.register("quick", "96x72, 32 views (gsffs demo --quick)")(
    lambda: RoomConfig(width=96, height=72, n_views=32)
)
ROOMS.register("tiny", "48x36, 16 views (the test suite's audit)")(
    lambda: RoomConfig(width=48, height=36, n_views=16)
)


# ---- procedural textures ----------------------------------------------------------------


class Noise:
    """Fractal value noise on a hashed 3D lattice (deterministic from a seed)."""

    def __init__(self, seed: int) -> None:
        rng = np.random.default_rng(seed)
        self.perm = rng.permutation(256).astype(np.int64)
        self.values = rng.random(256)

    def _lattice(self, ix: np.ndarray, iy: np.ndarray, iz: np.ndarray) -> np.ndarray:
        p = self.perm
        return self.values[p[(ix + p[(iy + p[iz & 255]) & 255]) & 255]]

    def value(self, pts: np.ndarray) -> np.ndarray:
        base = np.floor(pts).astype(np.int64)
        f = pts - base
        f = f * f * (3 - 2 * f)  # smoothstep
        out = np.zeros(len(pts))
        for dx in (0, 1):
            for dy in (0, 1):
                for dz in (0, 1):
                    w = (
                        (f[:, 0] if dx else 1 - f[:, 0])
                        * (f[:, 1] if dy else 1 - f[:, 1])
                        * (f[:, 2] if dz else 1 - f[:, 2])
                    )
                    out += w * self._lattice(base[:, 0] + dx, base[:, 1] + dy, base[:, 2] + dz)
        return out

    def fractal(self, pts: np.ndarray, octaves: int = 4) -> np.ndarray:
        total, amp, norm = np.zeros(len(pts)), 1.0, 0.0
        for o in range(octaves):
            total += amp * self.value(pts * (2.0**o) + 17.0 * o)
            norm += amp
            amp *= 0.5
        return total / norm


def _mix(a: np.ndarray, b: np.ndarray, t: np.ndarray) -> np.ndarray:
    return a[None] * (1 - t[:, None]) + b[None] * t[:, None]


def _floor_texture(p: np.ndarray, noise: Noise) -> np.ndarray:
    # Wooden planks 0.25 m wide with per-plank tint and grain.
    plank = np.floor(p[:, 0] / 0.25)
    offset = (plank * 0.37) % 1.0
    joint = ((p[:, 1] + offset * 1.7) % 1.7) < 0.02
    tint = noise.value(np.stack([plank * 3.1, plank, np.zeros_like(plank)], 1))
    grain = noise.fractal(np.stack([p[:, 0] * 40, p[:, 1] * 3, plank], 1), 3)
    col = _mix(np.array([0.45, 0.28, 0.14]), np.array([0.75, 0.55, 0.32]), 0.6 * tint + 0.4 * grain)
    gap = (np.abs((p[:, 0] / 0.25) - np.round(p[:, 0] / 0.25)) < 0.04) | joint
    col[gap] *= 0.35
    return col


def _brick_texture(u: np.ndarray, v: np.ndarray, noise: Noise) -> np.ndarray:
    row = np.floor(v / 0.12)
    shifted = u + (row % 2) * 0.12
    col_idx = np.floor(shifted / 0.24)
    mortar = ((v % 0.12) < 0.012) | ((shifted % 0.24) < 0.012)
    tone = noise.value(np.stack([col_idx * 1.3, row * 2.1, np.ones_like(row)], 1))
    speck = noise.fractal(np.stack([u * 30, v * 30, np.full_like(u, 5.0)], 1), 2)
    col = _mix(np.array([0.55, 0.18, 0.12]), np.array([0.8, 0.42, 0.3]), 0.7 * tone + 0.3 * speck)
    col[mortar] = np.array([0.82, 0.8, 0.75])
    return col


def _poster_wall(u: np.ndarray, v: np.ndarray, noise: Noise, seed: int) -> np.ndarray:
    # Plaster with a few framed posters of random colour blobs and stripes.
    base = 0.78 + 0.12 * noise.fractal(np.stack([u * 6, v * 6, np.full_like(u, 9.0)], 1))
    col = np.stack([base, base * 0.97, base * 0.9], 1)
    rng = np.random.default_rng(seed)
    for _ in range(4):
        u0, v0 = rng.uniform(-1.6, 1.2), rng.uniform(0.6, 1.6)
        w, h = rng.uniform(0.4, 0.8), rng.uniform(0.4, 0.7)
        inside = (u > u0) & (u < u0 + w) & (v > v0) & (v < v0 + h)
        frame = inside & ~(
            (u > u0 + 0.03) & (u < u0 + w - 0.03) & (v > v0 + 0.03) & (v < v0 + h - 0.03)
        )
        hue = rng.random(3)
        n = noise.fractal(np.stack([u * 9 + u0 * 10, v * 9, np.full_like(u, u0)], 1), 3)
        stripes = 0.5 + 0.5 * np.sin((u * rng.uniform(8, 20)) + 4 * n)
        poster = _mix(hue, 1 - hue, stripes)
        col[inside] = poster[inside]
        col[frame] = 0.1
    return col


def _checker(p: np.ndarray, size: float, a, b, noise: Noise) -> np.ndarray:
    c = (np.floor(p[:, 0] / size) + np.floor(p[:, 1] / size) + np.floor(p[:, 2] / size)) % 2
    n = 0.15 * noise.fractal(p * 12.0, 2)
    return _mix(np.asarray(a, float), np.asarray(b, float), c) * (0.9 + n)[:, None]


# ---- geometry: planes, boxes, spheres ---------------------------------------------------


@dataclass
class Hit:
    t: np.ndarray  # [R] ray parameter (inf = miss)
    normal: np.ndarray  # [R, 3]
    surface: np.ndarray  # [R] int surface id


def _intersect_room(origins: np.ndarray, dirs: np.ndarray) -> Hit:
    """Inside of the room box: the exit distance and the face hit."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t_hi = np.where(dirs > 0, (ROOM_MAX - origins) / dirs, (ROOM_MIN - origins) / dirs)
    t_hi = np.where(np.isfinite(t_hi) & (t_hi > 0), t_hi, np.inf)
    axis = np.argmin(t_hi, 1)
    t = t_hi[np.arange(len(t_hi)), axis]
    sign = np.sign(dirs[np.arange(len(dirs)), axis])
    normal = np.zeros_like(dirs)
    normal[np.arange(len(dirs)), axis] = -sign
    # surface ids: 0 floor, 1 ceiling, 2 wall x-, 3 wall x+, 4 wall y-, 5 wall y+
    surface = np.where(
        axis == 2,
        np.where(sign < 0, 0, 1),
        np.where(axis == 0, np.where(sign < 0, 2, 3), np.where(sign < 0, 4, 5)),
    )
    return Hit(t, normal, surface)


def _intersect_box(origins, dirs, lo, hi, surface_id, hit: Hit) -> None:
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (lo - origins) / dirs
        t2 = (hi - origins) / dirs
    tmin = np.nanmax(np.minimum(t1, t2), 1)
    tmax = np.nanmin(np.maximum(t1, t2), 1)
    ok = (tmax >= tmin) & (tmin > 1e-4) & (tmin < hit.t)
    if not ok.any():
        return
    pts = origins[ok] + tmin[ok, None] * dirs[ok]
    center, half = (lo + hi) / 2, (hi - lo) / 2
    rel = (pts - center) / half
    axis = np.argmax(np.abs(rel), 1)
    n = np.zeros_like(pts)
    n[np.arange(len(pts)), axis] = np.sign(rel[np.arange(len(pts)), axis])
    hit.t[ok], hit.normal[ok], hit.surface[ok] = tmin[ok], n, surface_id


def _intersect_sphere(origins, dirs, center, radius, surface_id, hit: Hit) -> None:
    oc = origins - center
    b = (oc * dirs).sum(1)
    c = (oc * oc).sum(1) - radius * radius
    disc = b * b - c
    with np.errstate(invalid="ignore"):
        t = -b - np.sqrt(disc)
    ok = (disc > 0) & (t > 1e-4) & (t < hit.t)
    if not ok.any():
        return
    pts = origins[ok] + t[ok, None] * dirs[ok]
    hit.t[ok], hit.normal[ok], hit.surface[ok] = t[ok], (pts - center) / radius, surface_id


BOXES = [  # (lo, hi, surface id): a table top and legs, two crates, a shelf
    (np.array([-0.6, -0.4, 0.72]), np.array([0.6, 0.4, 0.78]), 6),
    (np.array([-0.58, -0.38, 0.0]), np.array([-0.52, -0.32, 0.72]), 7),
    (np.array([0.52, -0.38, 0.0]), np.array([0.58, -0.32, 0.72]), 7),
    (np.array([-0.58, 0.32, 0.0]), np.array([-0.52, 0.38, 0.72]), 7),
    (np.array([0.52, 0.32, 0.0]), np.array([0.58, 0.38, 0.72]), 7),
    (np.array([-1.8, 1.6, 0.0]), np.array([-1.2, 2.3, 0.55]), 8),
    (np.array([1.1, -2.3, 0.0]), np.array([1.8, -1.7, 0.9]), 9),
    (np.array([1.6, 0.5, 0.9]), np.array([2.0, 2.0, 0.95]), 7),
]
SPHERES = [  # (center, radius, surface id)
    (np.array([0.15, 0.05, 0.93]), 0.15, 10),
    (np.array([-0.3, -0.15, 0.86]), 0.08, 11),
    (np.array([1.4, 1.2, 0.3]), 0.3, 11),
]
PALETTE = {  # surface id -> checker colours a, b and checker size (m)
    6: ((0.35, 0.22, 0.1), (0.55, 0.38, 0.2), 0.1),
    7: ((0.15, 0.15, 0.18), (0.3, 0.3, 0.35), 0.05),
    8: ((0.2, 0.45, 0.7), (0.9, 0.85, 0.3), 0.1),
    9: ((0.8, 0.2, 0.2), (0.95, 0.9, 0.85), 0.15),
    10: ((0.1, 0.6, 0.3), (0.95, 0.95, 0.9), 0.05),
    11: ((0.7, 0.3, 0.7), (0.2, 0.2, 0.6), 0.06),
}
WALLS = {2: "brick", 3: "poster", 4: "poster", 5: "brick"}  # wall surface id -> material


@dataclass(frozen=True)
class RoomLayout:
    """What is in the room and how it is lit (the default: the demo's room)."""

    boxes: list = field(default_factory=lambda: list(BOXES))
    spheres: list = field(default_factory=lambda: list(SPHERES))
    palette: dict = field(default_factory=lambda: dict(PALETTE))
    walls: dict = field(default_factory=lambda: dict(WALLS))
    light: np.ndarray = field(default_factory=lambda: LIGHT.copy())
    ambient: float = 0.35
    strength: float = 0.75
    light_colour: np.ndarray = field(default_factory=lambda: np.ones(3))


def room_layout(seed: int, vary: bool) -> RoomLayout:
    """The demo's room, or (``vary``) furniture, materials and light drawn from ``seed``.

    Drawn furniture keeps clear of the camera loop (an ellipse of radii 1.25 x 1.6 m at
    1.3-1.6 m height): the table stays inside it, crates and the shelf against the walls.
    """
    if not vary:
        return RoomLayout()
    rng = np.random.default_rng([seed, 7])
    boxes, spheres = [], []
    # the table: a top on four legs, inside the loop
    cx, cy = rng.uniform(-0.2, 0.2, 2)
    hx, hy, top = rng.uniform(0.4, 0.65), rng.uniform(0.3, 0.45), rng.uniform(0.62, 0.85)
    boxes.append((np.array([cx - hx, cy - hy, top - 0.06]), np.array([cx + hx, cy + hy, top]), 6))
    for sx in (-1, 1):
        for sy in (-1, 1):
            lx, ly = cx + sx * (hx - 0.05), cy + sy * (hy - 0.05)
            boxes.append(
                (
                    np.array([lx - 0.03, ly - 0.03, 0.0]),
                    np.array([lx + 0.03, ly + 0.03, top - 0.06]),
                    7,
                )
            )
    # crates against the walls (outside the loop: |x| > 1.45 or |y| > 1.85)
    for k in range(int(rng.integers(1, 5))):
        w, d, h = rng.uniform(0.35, 0.8), rng.uniform(0.35, 0.7), rng.uniform(0.35, 1.1)
        if rng.random() < 0.5:  # against an x wall
            x0 = ROOM_MAX[0] - d if rng.random() < 0.5 else ROOM_MIN[0]
            y0 = rng.uniform(ROOM_MIN[1] + 0.1, ROOM_MAX[1] - 0.1 - w)
            lo, hi = np.array([x0, y0, 0.0]), np.array([x0 + d, y0 + w, h])
        else:
            y0 = ROOM_MAX[1] - d if rng.random() < 0.5 else ROOM_MIN[1]
            x0 = rng.uniform(ROOM_MIN[0] + 0.1, ROOM_MAX[0] - 0.1 - w)
            lo, hi = np.array([x0, y0, 0.0]), np.array([x0 + w, y0 + d, h])
        boxes.append((lo, hi, 8 + k % 2))
    if rng.random() < 0.7:  # a shelf on one wall
        z = rng.uniform(0.8, 1.9)
        if rng.random() < 0.5:
            x0 = ROOM_MAX[0] - 0.4 if rng.random() < 0.5 else ROOM_MIN[0]
            y0 = rng.uniform(-2.0, 0.5)
            boxes.append((np.array([x0, y0, z]), np.array([x0 + 0.4, y0 + 1.5, z + 0.05]), 7))
        else:
            y0 = ROOM_MAX[1] - 0.4 if rng.random() < 0.5 else ROOM_MIN[1]
            x0 = rng.uniform(-1.6, 0.2)
            boxes.append((np.array([x0, y0, z]), np.array([x0 + 1.4, y0 + 0.4, z + 0.05]), 7))
    # balls on the table and on the floor by the walls
    for _ in range(int(rng.integers(1, 4))):
        r = rng.uniform(0.05, 0.16)
        pos = np.array(
            [cx + rng.uniform(-0.7, 0.7) * hx, cy + rng.uniform(-0.7, 0.7) * hy, top + r]
        )
        spheres.append((pos, r, 10 + int(rng.integers(0, 2))))
    for _ in range(int(rng.integers(0, 3))):
        r = rng.uniform(0.15, 0.35)
        ang = rng.uniform(0, 2 * math.pi)
        pos = np.array([1.65 * math.cos(ang), 2.1 * math.sin(ang), r])
        pos[:2] = np.clip(pos[:2], ROOM_MIN[:2] + r, ROOM_MAX[:2] - r)
        spheres.append((pos, r, 11))
    palette = {
        k: (
            tuple(rng.uniform(0.05, 0.9, 3)),
            tuple(rng.uniform(0.1, 1.0, 3)),
            rng.uniform(0.04, 0.2),
        )
        for k in PALETTE
    }
    walls = {k: str(rng.choice(["brick", "poster", "plaster"])) for k in WALLS}
    light = np.array([rng.uniform(-1.5, 1.5), rng.uniform(-2.0, 2.0), rng.uniform(1.9, 2.5)])
    warm = rng.uniform(-0.15, 0.15)
    return RoomLayout(
        boxes,
        spheres,
        palette,
        walls,
        light,
        ambient=float(rng.uniform(0.2, 0.45)),
        strength=float(rng.uniform(0.5, 1.0)),
        light_colour=np.array([1.0 + warm, 1.0, 1.0 - warm]),
    )


def _plaster_wall(u: np.ndarray, v: np.ndarray, noise: Noise, seed: int) -> np.ndarray:
    # Painted plaster with a wainscot band: a plain wall beside the brick and poster ones.
    rng = np.random.default_rng(seed)
    paint, band = rng.uniform(0.35, 0.9, 3), rng.uniform(0.1, 0.7, 3)
    n = 0.85 + 0.15 * noise.fractal(np.stack([u * 5, v * 5, np.full_like(u, 3.0)], 1))
    col = np.where((v < rng.uniform(0.7, 1.1))[:, None], band[None], paint[None]) * n[:, None]
    return col


def _shade(pts: np.ndarray, hit: Hit, noise: Noise, seed: int, layout: RoomLayout) -> np.ndarray:
    col = np.zeros_like(pts)
    s = hit.surface
    masks = {k: s == k for k in range(12)}
    if masks[0].any():
        col[masks[0]] = _floor_texture(pts[masks[0]], noise)
    if masks[1].any():
        p = pts[masks[1]]
        col[masks[1]] = 0.9 - 0.08 * noise.fractal(p * 3, 2)[:, None]
    for k, (uu, vv) in {2: (1, 2), 3: (1, 2), 4: (0, 2), 5: (0, 2)}.items():
        if masks[k].any():
            p = pts[masks[k]]
            material = layout.walls[k]
            if material == "brick":
                col[masks[k]] = _brick_texture(p[:, uu] + 7 * k, p[:, vv], noise)
            elif material == "poster":
                col[masks[k]] = _poster_wall(p[:, uu], p[:, vv], noise, seed + k)
            else:
                col[masks[k]] = _plaster_wall(p[:, uu], p[:, vv], noise, seed + k)
    for k, (a, b, size) in layout.palette.items():
        if masks[k].any():
            col[masks[k]] = _checker(pts[masks[k]], size, a, b, noise)
    to_light = layout.light - pts
    dist = np.linalg.norm(to_light, axis=1, keepdims=True)
    lambert = np.clip((hit.normal * to_light / dist).sum(1), 0, 1)
    light = layout.ambient + layout.strength * lambert / (1 + 0.08 * dist[:, 0] ** 2)
    return np.clip(col * light[:, None] * layout.light_colour[None], 0, 1)


def render_view(
    w2c: np.ndarray,
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    width: int,
    height: int,
    seed: int = 0,
    layout: RoomLayout | None = None,
):
    """RGB [H, W, 3] in [0, 1] and z-depth [H, W] (metres) of the room seen from ``w2c``
    (``layout``: what is in it; default the demo's room)."""
    layout = layout or RoomLayout()
    c2w = invert_pose(w2c)
    xs, ys = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    d_cam = np.stack([(xs - cx) / fx, (ys - cy) / fy, np.ones_like(xs)], -1).reshape(-1, 3)
    dirs_unnorm = d_cam @ c2w[:3, :3].T
    norm = np.linalg.norm(dirs_unnorm, axis=1, keepdims=True)
    dirs = dirs_unnorm / norm
    origins = np.broadcast_to(c2w[:3, 3], dirs.shape).copy()
    hit = _intersect_room(origins, dirs)
    for lo, hi, sid in layout.boxes:
        _intersect_box(origins, dirs, lo, hi, sid, hit)
    for center, radius, sid in layout.spheres:
        _intersect_sphere(origins, dirs, center, radius, sid, hit)
    pts = origins + hit.t[:, None] * dirs
    rgb = _shade(pts, hit, Noise(seed), seed, layout)
    depth = hit.t / norm[:, 0]  # distance along the ray -> camera z
    return rgb.reshape(height, width, 3), depth.reshape(height, width)


def trajectory(n_views: int) -> list[np.ndarray]:
    """A closed loop around the table, looking across the room (world-to-camera, OpenCV)."""
    poses = []
    for k in range(n_views):
        t = 2 * math.pi * k / n_views
        center = np.array([1.25 * math.cos(t), 1.6 * math.sin(t), 1.45 + 0.12 * math.sin(3 * t)])
        target = np.array(
            [0.6 * math.cos(t + math.pi + 0.6), 0.8 * math.sin(t + math.pi + 0.6), 0.75]
        )
        z = target - center
        z /= np.linalg.norm(z)
        x = np.cross(z, np.array([0.0, 0.0, 1.0]))
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        rot = np.stack([x, y, z])
        w2c = np.eye(4)
        w2c[:3, :3], w2c[:3, 3] = rot, -rot @ center
        poses.append(w2c)
    return poses


def generate_room(
    out_dir: str | Path, cfg: RoomConfig = RoomConfig(), progress: bool = False
) -> Path:
    """Write the room scene to ``out_dir`` (transforms.json, images/, depth/, split files)."""

    out = Path(out_dir)
    (out / "images").mkdir(parents=True, exist_ok=True)
    (out / "depth").mkdir(parents=True, exist_ok=True)
    f = cfg.width / (2 * math.tan(math.radians(cfg.fov_deg) / 2))
    cx, cy = cfg.width / 2 + 0.5, cfg.height / 2 - 0.5  # a principal point off the center
    frames, mapping, query = [], [], []
    poses = trajectory(cfg.n_views)
    layout = room_layout(cfg.seed, cfg.vary)
    for k, w2c in enumerate(poses):
        rgb, depth = render_view(w2c, f, f, cx, cy, cfg.width, cfg.height, cfg.seed, layout)
        stem = f"frame_{k:04d}"
        write_png_atomic(out / "images" / f"{stem}.png", (rgb * 255 + 0.5).astype(np.uint8))
        mm = np.clip(np.round(depth * 1000), 0, 65534).astype(np.uint16)
        write_png_atomic(out / "depth" / f"{stem}.png", mm)
        frames.append(
            {
                "file_path": f"images/{stem}.png",
                "depth_file_path": f"depth/{stem}.png",
                "transform_matrix": w2c_opencv_to_c2w_opengl(w2c).tolist(),
            }
        )
        (query if k % cfg.query_every == cfg.query_every // 2 else mapping).append(stem)
        if progress:
            print(f"\r[room] rendered {k + 1}/{cfg.n_views}", end="", flush=True)
    if progress:
        print()
    meta = {
        "fl_x": f,
        "fl_y": f,
        "cx": cx,
        "cy": cy,
        "w": cfg.width,
        "h": cfg.height,
        "depth_unit_scale_factor": 0.001,
        "gsffs_room": asdict(cfg),
        "frames": frames,
    }
    write_text_atomic(out / "split_mapping.txt", "\n".join(mapping) + "\n")
    write_text_atomic(out / "split_query.txt", "\n".join(query) + "\n")
    # transforms.json last: its presence marks a complete scene.
    write_text_atomic(out / "transforms.json", json.dumps(meta, indent=1))
    return out
