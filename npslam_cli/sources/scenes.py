"""Scene geometry for the simulate presets: the paper's world (objects placed at random on the plane, the
class names, the back-and-forth path through them), the perceptual-aliasing office and the paper's world
repeated as tiles. Only layouts and true trajectories; the sensor, noise and log are in
`npslam_cli.sources.simulate`."""

from __future__ import annotations

import numpy as np
import pandas as pd

from npslam_cli.config import SimulateConfig
from npslam_cli.errors import ConfigError

MAX_DRAWS_PER_OBJECT = 1000  # place_objects gives up after this many draws per object
CLASS_NAMES = ["chair", "screen", "keyboard", "cup", "toy_car", "lamp", "plant", "book", "bottle", "bag"]


def place_objects(cfg: SimulateConfig, rng: np.random.Generator) -> pd.DataFrame:
    """Objects uniformly in the square, at least `min_object_separation` apart, round-robin classes."""
    n = cfg.n_classes * cfg.objects_per_class
    pts = np.zeros((n, 2))
    placed = 0
    # rejection sampling, bounded: a scene too crowded for the separation would otherwise draw for ever
    for _ in range(MAX_DRAWS_PER_OBJECT * n):
        if placed == n:
            break
        p = rng.uniform(0.0, cfg.area, size=2)
        if (np.linalg.norm(pts[:placed] - p, axis=1) >= cfg.min_object_separation).all():
            pts[placed] = p
            placed += 1
    if placed < n:
        raise ConfigError(f"simulate: could not place {n} objects ({cfg.n_classes} classes x {cfg.objects_per_class}) "
                          f"at least {cfg.min_object_separation:g} m apart in a {cfg.area:g} m square (placed {placed} "
                          f"in {MAX_DRAWS_PER_OBJECT * n} draws): enlarge simulate.area, or lower "
                          "simulate.min_object_separation or simulate.objects_per_class")
    xy = pts
    labels = [class_names(cfg)[k % cfg.n_classes] for k in range(n)]
    return pd.DataFrame({"object": np.arange(n, dtype=np.int64), "label": labels,
                         "x": xy[:, 0], "y": xy[:, 1], "z": np.zeros(n)})


def class_names(cfg: SimulateConfig) -> list[str]:
    if cfg.n_classes <= len(CLASS_NAMES):
        return CLASS_NAMES[: cfg.n_classes]
    return [f"class{k}" for k in range(cfg.n_classes)]


def lawnmower_path(cfg: SimulateConfig) -> np.ndarray:
    """True planar poses (x, y, yaw), `step` apart by arc length, along back-and-forth rows.

    Rows run along x at y = 12.5%, 37.5%, 62.5%, 87.5% of the area (up), then 75%, 50%, 25%
    (down, between the first ones), and so on, joined by half circles. Every object is passed
    by several rows from both directions, so the loops close row by row as in the paper.
    """
    a = cfg.area
    pattern = [0.125, 0.375, 0.625, 0.875, 0.75, 0.5, 0.25]
    x0, x1 = 0.15 * a, 0.85 * a
    need = cfg.n_poses * cfg.step + 1.0
    pts: list[np.ndarray] = []
    length, row, heading = 0.0, 0, 1.0
    while length < need:
        y = pattern[row % len(pattern)] * a
        xs = np.linspace(x0, x1, 200) if heading > 0 else np.linspace(x1, x0, 200)
        pts.append(np.column_stack([xs, np.full_like(xs, y)]))
        y_next = pattern[(row + 1) % len(pattern)] * a
        r = (y_next - y) / 2.0
        phi = np.linspace(-np.pi / 2, np.pi / 2, 100)[1:-1]
        cx = xs[-1]
        arc_x = cx + heading * abs(r) * np.cos(phi)
        arc_y = y + r + r * np.sin(phi)
        pts.append(np.column_stack([arc_x, arc_y]))
        length += (x1 - x0) + np.pi * abs(r)
        row, heading = row + 1, -heading
    curve = np.vstack(pts)
    seg = np.linalg.norm(np.diff(curve, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    want = np.arange(cfg.n_poses) * cfg.step
    x = np.interp(want, arc, curve[:, 0])
    y = np.interp(want, arc, curve[:, 1])
    ahead = want + 0.05
    yaw = np.arctan2(np.interp(ahead, arc, curve[:, 1]) - y, np.interp(ahead, arc, curve[:, 0]) - x)
    return np.column_stack([x, y, yaw])


# The aliasing office (m): two rows of five identical chairs, a row of four identical screens and
# three objects of their own, inside a rounded-rectangle loop the robot drives around.
CHAIR_ROWS_Y = (3.0, 4.2)
CHAIR_X = tuple(3.0 + 1.2 * i for i in range(5))
SCREEN_Y = 6.6
SCREEN_X = tuple(3.6 + 1.2 * i for i in range(4))
SINGLES = (("plant", 13.4, 3.6), ("lamp", -2.6, 3.6), ("bag", 5.4, 0.0))
ALIASING_CLASSES = ["chair", "screen", "plant", "lamp", "bag"]
LOOP = (-1.4, 1.8, 12.2, 5.4, 1.2)  # x0, y0, x1, y1, corner radius
LAYOUT_JITTER = 0.05  # per-seed jitter of every object (m)
TILE_GAP = 0.0  # tiles side by side (m): the last rows of one tile see the first objects of the next


def aliasing_objects(rng: np.random.Generator) -> pd.DataFrame:
    """The office's 17 objects (ids 0-16: chairs, screens, singles), each moved by a small per-seed jitter."""
    rows = [("chair", x, y) for y in CHAIR_ROWS_Y for x in CHAIR_X]
    rows += [("screen", x, SCREEN_Y) for x in SCREEN_X]
    rows += list(SINGLES)
    xy = np.array([[r[1], r[2]] for r in rows]) + rng.normal(0.0, LAYOUT_JITTER, (len(rows), 2))
    return pd.DataFrame({"object": np.arange(len(rows), dtype=np.int64), "label": [r[0] for r in rows],
                         "x": xy[:, 0], "y": xy[:, 1], "z": np.zeros(len(rows))})


def _arc(cx: float, cy: float, r: float, a0: float, a1: float, n: int = 60) -> np.ndarray:
    a = np.linspace(a0, a1, n)
    return np.column_stack([cx + r * np.cos(a), cy + r * np.sin(a)])


def office_loop() -> np.ndarray:
    """The closed route (dense points, counter-clockwise from the bottom-left corner, heading +x)."""
    x0, y0, x1, y1, r = LOOP
    parts = [np.column_stack([np.linspace(x0 + r, x1 - r, 200), np.full(200, y0)]),
             _arc(x1 - r, y0 + r, r, -np.pi / 2, 0.0),
             np.column_stack([np.full(200, x1), np.linspace(y0 + r, y1 - r, 200)]),
             _arc(x1 - r, y1 - r, r, 0.0, np.pi / 2),
             np.column_stack([np.linspace(x1 - r, x0 + r, 200), np.full(200, y1)]),
             _arc(x0 + r, y1 - r, r, np.pi / 2, np.pi),
             np.column_stack([np.full(200, x0), np.linspace(y1 - r, y0 + r, 200)]),
             _arc(x0 + r, y0 + r, r, np.pi, 1.5 * np.pi)]
    return np.vstack(parts)


def loop_length() -> float:
    """Length of one lap of the office loop (m)."""
    x0, y0, x1, y1, r = LOOP
    return float(2 * (x1 - x0) + 2 * (y1 - y0) - 8 * r + 2 * np.pi * r)


def sample_curve(curve: np.ndarray, n: int, step: float, closed: bool = False) -> np.ndarray:
    """`n` poses (x, y, yaw) `step` apart by arc length along a dense polyline (repeated when closed)."""
    if closed:
        curve = np.vstack([curve, curve[:1]])
    seg = np.linalg.norm(np.diff(curve, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-12])
    curve = curve[keep]
    arc = np.concatenate([[0.0], np.cumsum(seg[seg > 1e-12])])
    want = np.arange(n) * step
    ahead = want + 0.05
    if closed:
        want, ahead = want % arc[-1], ahead % arc[-1]
    x, y = np.interp(want, arc, curve[:, 0]), np.interp(want, arc, curve[:, 1])
    yaw = np.arctan2(np.interp(ahead, arc, curve[:, 1]) - y, np.interp(ahead, arc, curve[:, 0]) - x)
    return np.column_stack([x, y, yaw])


def tile_columns(n_tiles: int) -> int:
    """Tiles per row of the grid: ceil(sqrt(n)) rounded up to an odd number, so that every row of
    tiles ends at its top edge and the next row starts right above it."""
    c = int(np.ceil(np.sqrt(n_tiles) - 1e-9))
    return c if c % 2 == 1 else c + 1


def tile_origins(n_tiles: int, area: float) -> np.ndarray:
    """(n, 2) lower-left corners of the tiles in visiting order: a grid `tile_columns` wide, rows of
    tiles visited left to right, then right to left (a serpentine), each tile `area` + TILE_GAP apart."""
    cols = tile_columns(n_tiles)
    out = []
    for k in range(n_tiles):
        row, j = divmod(k, cols)
        col = j if row % 2 == 0 else cols - 1 - j
        out.append((col * (area + TILE_GAP), row * (area + TILE_GAP)))
    return np.array(out, dtype=float).reshape(-1, 2)


def _half_turn(x: float, y: float, dy: float, side: float) -> np.ndarray:
    """Half circle from (x, y) to (x, y + dy), bulging to +x (side 1) or -x (side -1), ends excluded."""
    r = dy / 2.0
    phi = np.linspace(-np.pi / 2, np.pi / 2, 60)[1:-1]
    return np.column_stack([x + side * abs(r) * np.cos(phi), y + r + r * np.sin(phi)])


def tile_rows(area: float, origin: tuple[float, float], top_down: bool, leftward: bool = False) -> np.ndarray:
    """One tile's lawnmower (dense points): seven rows along x, `area`/8 apart, joined by half circles.

    Rows run from 15% to 85% of the side at y = 12.5%, 25%, ..., 87.5% of it (from the top when
    `top_down`), alternately forwards and backwards (forwards is -x when `leftward`), so
    neighbouring rows see the same objects from both directions; the last row ends on the far
    side, heading the way the first started.
    """
    ox, oy = origin
    a, b = ox + 0.15 * area, ox + 0.85 * area
    x0, x1 = (b, a) if leftward else (a, b)
    ys = [oy + (k + 1) * area / 8.0 for k in range(7)]
    if top_down:
        ys = ys[::-1]
    pts: list[np.ndarray] = []
    for k, y in enumerate(ys):
        xs = np.linspace(x0, x1, 200) if k % 2 == 0 else np.linspace(x1, x0, 200)
        pts.append(np.column_stack([xs, np.full(200, y)]))
        if k + 1 < len(ys):
            side = 1.0 if (xs[-1] > xs[0]) else -1.0
            pts.append(_half_turn(xs[-1], y, ys[k + 1] - y, side))
    return np.vstack(pts)


def tiles_path(area: float, n_tiles: int, step: float) -> np.ndarray:
    """True poses over `n_tiles` tiles on the grid of `tile_origins`: a lawnmower over each, bottom-up
    and top-down in turn, joined within a row of tiles by a straight transit at the same height and
    from one row of tiles to the next by a half circle up into the first row of the tile above, so
    later rows of tiles see the objects of earlier ones (loops close across the whole grid)."""
    cols = tile_columns(n_tiles)
    parts: list[np.ndarray] = []
    for k, origin in enumerate(tile_origins(n_tiles, area)):
        row, j = divmod(k, cols)
        tile = tile_rows(area, (float(origin[0]), float(origin[1])), top_down=j % 2 == 1, leftward=row % 2 == 1)
        if parts and j == 0:  # up into the next row of tiles
            end = parts[-1][-1]
            parts.append(_half_turn(float(end[0]), float(end[1]), float(tile[0, 1] - end[1]), 1.0 if row % 2 == 1 else -1.0))
        parts.append(tile)
    curve = np.vstack(parts)
    length = float(np.linalg.norm(np.diff(curve, axis=0), axis=1).sum())
    return sample_curve(curve, int(np.floor(length / step + 1e-9)) + 1, step)


# The hand-held office (office3d preset): 28 objects of 7 classes on the walls' shelves and tables of a room,
# seen from a camera walked in laps of a circle at chest height.
OFFICE3D_CLASSES = ["chair", "monitor", "keyboard", "cup", "book", "plant", "bottle"]
OFFICE3D_RADIUS = 1.2  # the camera's circle (m)
OFFICE3D_WALL = 3.2  # the objects' distance from the room's centre (m)


def office3d_objects(rng: np.random.Generator) -> pd.DataFrame:
    """28 objects (4 of each class), evenly around the walls at jittered angles, at the heights of a floor, a
    table and a shelf by class."""
    heights = {"chair": 0.45, "monitor": 1.1, "keyboard": 0.75, "cup": 0.8, "book": 1.5, "plant": 0.3, "bottle": 0.9}
    labels = [c for _ in range(4) for c in OFFICE3D_CLASSES]
    a = np.linspace(0.0, 2.0 * np.pi, len(labels), endpoint=False) + rng.uniform(-0.06, 0.06, len(labels))
    r = OFFICE3D_WALL + rng.uniform(-0.3, 0.3, len(labels))
    z = np.array([heights[c] for c in labels]) + rng.uniform(-0.1, 0.1, len(labels))
    return pd.DataFrame({"object": np.arange(len(labels), dtype=np.int64), "label": labels,
                         "x": r * np.cos(a), "y": r * np.sin(a), "z": z})


def handheld_path(n: int, step: float) -> np.ndarray:
    """(n, 7) poses x y z qx qy qz qw: counter-clockwise laps of a circle at about 1.4 m, the camera (x forward,
    z up) looking outward, 30 degrees ahead of the radius, with a slow wobble of height, pitch and roll."""
    from scipy.spatial.transform import Rotation

    s = np.arange(n) * step
    a = s / OFFICE3D_RADIUS
    xyz = np.column_stack([OFFICE3D_RADIUS * np.cos(a), OFFICE3D_RADIUS * np.sin(a), 1.4 + 0.05 * np.sin(0.7 * s)])
    yaw = a + np.radians(30.0)
    pitch = np.radians(8.0) * np.sin(0.45 * s)
    roll = np.radians(4.0) * np.sin(0.9 * s + 1.0)
    q = Rotation.from_euler("ZYX", np.column_stack([yaw, pitch, roll])).as_quat()
    return np.column_stack([xyz, q])
