"""Simulated indoor scenes: rooms, objects as oriented 3D boxes, texture points, handheld trajectories.

A :class:`Scene` is a room ``[0, Lx] x [0, Ly] x [0, H]`` (world z up, metres) holding *entities*,
oriented boxes that play three roles at once:

* occluders of a z-buffer on box proxies (:mod:`prago_cli.lab.synth.boxes`),
* things an objectness detector fires on (objects, furniture, wall items, background regions such as
  posters, doors or rugs, parts of furniture such as drawers and cushions, stair steps, and, mostly for
  proposal-like boxes, *groups* of neighbouring entities and *stuff*: patches of wall or floor),
* carriers of texture: keypoints sampled on their faces. Objects of a *cluster* (chairs, monitors, books,
  chess pieces, railing posts) have nearly the same size and share one texture pattern, so a keypoint of
  one has a look-alike on every other member: the repeated structure behind wrong box associations and
  structured feature mismatches.

Room structure (floor, walls) carries texture points too. Each scene has a few handheld
:class:`Trajectory` objects (smooth Catmull-Rom paths of the camera centre and of a look-at target, with
roll), like the several sequences 7-Scenes records per scene.

Scene *families* (:data:`FAMILIES`) are the unit of held-out testing: ``office``, ``kitchen``, ``living``,
``tabletop`` (chess/heads-like: many small objects on one table, close cameras), ``corridor`` (long and
narrow, wall items) and ``stairs`` (a staircase: strong camera height changes).

Entry points: :func:`make_scene` and :meth:`Trajectory.poses`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

__all__ = [
    "FAMILIES",
    "FAMILY_NAMES",
    "FamilySpec",
    "Scene",
    "SceneParams",
    "Trajectory",
    "look_at_world_from_cam",
    "make_scene",
]

# entity kinds
OBJECT, FURNITURE, WALL_ITEM, REGION, PART, SURFACE, STEP, GROUP, STUFF = range(9)
KIND_NAMES = ("object", "furniture", "wall_item", "region", "part", "surface", "step", "group", "stuff")

_SIGNS = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)  # (8, 3)
UP = np.array([0.0, 0.0, 1.0])
FACING_PROB = 0.5  # share of clusters whose members alternate by 180 degrees of yaw (facing each other)


@dataclass(frozen=True)
class Item:
    """A catalogue entry: what an object looks like and where it goes."""

    name: str
    place: str  # "table" | "floor" | "floor_wall" (against a wall) | "wall" | "wall_high" | "floor_flat" (rugs)
    lo: tuple[float, float, float]  # smallest (width, depth, height), metres
    hi: tuple[float, float, float]  # largest
    weight: float = 1.0  # relative frequency
    cluster_p: float = 0.0  # probability of coming as a cluster of look-alikes
    cluster_max: int = 1  # largest cluster
    parts: int = 0  # most parts (drawers, doors, cushions, screens) an objectness detector may fire on
    objectness: float = 0.8  # propensity of a detector to fire on it
    kind: int = OBJECT


def _I(*a, **k) -> Item:
    return Item(*a, **k)


_DESK_OBJECTS = (
    _I("monitor", "table", (0.45, 0.05, 0.30), (0.62, 0.20, 0.45), 1.2, 0.5, 3, 1, 0.95),
    _I("keyboard", "table", (0.40, 0.12, 0.02), (0.46, 0.16, 0.04), 0.8, 0.3, 2, 0, 0.5),
    _I("book", "table", (0.15, 0.03, 0.20), (0.25, 0.07, 0.30), 1.0, 0.6, 6, 0, 0.6),
    _I("cup", "table", (0.07, 0.07, 0.08), (0.10, 0.10, 0.12), 0.8, 0.3, 3, 0, 0.7),
    _I("lamp", "table", (0.12, 0.12, 0.30), (0.20, 0.20, 0.50), 0.5, 0.0, 1, 0, 0.8),
    _I("phone", "table", (0.15, 0.15, 0.08), (0.22, 0.20, 0.12), 0.4, 0.0, 1, 0, 0.6),
    _I("box", "table", (0.15, 0.10, 0.08), (0.40, 0.30, 0.25), 0.8, 0.3, 3, 0, 0.8),
    _I("binder", "table", (0.06, 0.28, 0.30), (0.08, 0.32, 0.32), 0.6, 0.6, 5, 0, 0.6),
)
_OFFICE_FLOOR = (
    _I("chair", "floor", (0.45, 0.45, 0.80), (0.60, 0.60, 1.05), 1.2, 0.6, 4, 1, 0.9, FURNITURE),
    _I("bin", "floor", (0.25, 0.25, 0.30), (0.35, 0.35, 0.45), 0.6, 0.0, 1, 0, 0.7),
    _I("cabinet", "floor_wall", (0.40, 0.50, 0.60), (0.80, 0.60, 1.30), 0.8, 0.3, 3, 3, 0.8, FURNITURE),
    _I("shelf", "floor_wall", (0.80, 0.30, 1.00), (1.20, 0.40, 1.90), 0.6, 0.2, 2, 3, 0.7, FURNITURE),
    _I("printer", "floor", (0.40, 0.40, 0.30), (0.55, 0.50, 0.45), 0.3, 0.0, 1, 1, 0.8),
    _I("plant", "floor", (0.30, 0.30, 0.50), (0.50, 0.50, 1.20), 0.4, 0.0, 1, 0, 0.8),
    _I("carton", "floor", (0.30, 0.25, 0.25), (0.60, 0.45, 0.45), 0.6, 0.4, 3, 0, 0.7),
)
_WALL_COMMON = (
    _I("poster", "wall", (0.40, 0.01, 0.50), (1.00, 0.02, 1.20), 1.0, 0.3, 3, 0, 0.5, REGION),
    _I("window", "wall", (0.80, 0.02, 0.90), (1.60, 0.04, 1.40), 0.6, 0.0, 1, 2, 0.4, REGION),
    _I("door", "floor_wall", (0.80, 0.03, 1.95), (0.95, 0.05, 2.10), 0.5, 0.0, 1, 1, 0.4, REGION),
    _I("clock", "wall", (0.25, 0.04, 0.25), (0.40, 0.06, 0.40), 0.3, 0.0, 1, 0, 0.8, WALL_ITEM),
    _I("switch", "wall", (0.08, 0.02, 0.08), (0.12, 0.03, 0.12), 0.3, 0.0, 1, 0, 0.3, WALL_ITEM),
)
_OFFICE_WALL = _WALL_COMMON + (
    _I("whiteboard", "wall", (1.00, 0.02, 0.80), (2.00, 0.03, 1.20), 0.6, 0.0, 1, 0, 0.5, REGION),
    _I("wall_shelf", "wall_high", (0.60, 0.25, 0.25), (1.20, 0.30, 0.35), 0.4, 0.0, 1, 0, 0.6, WALL_ITEM),
)
_KITCHEN_TOP = (
    _I("bottle", "table", (0.07, 0.07, 0.20), (0.10, 0.10, 0.35), 1.0, 0.6, 5, 0, 0.8),
    _I("jar", "table", (0.08, 0.08, 0.10), (0.14, 0.14, 0.20), 0.8, 0.6, 5, 0, 0.7),
    _I("kettle", "table", (0.15, 0.15, 0.20), (0.22, 0.22, 0.28), 0.5, 0.0, 1, 0, 0.9),
    _I("microwave", "table", (0.45, 0.35, 0.26), (0.55, 0.42, 0.32), 0.4, 0.0, 1, 1, 0.9),
    _I("toaster", "table", (0.25, 0.15, 0.18), (0.32, 0.20, 0.22), 0.4, 0.0, 1, 0, 0.8),
    _I("pot", "table", (0.18, 0.18, 0.12), (0.30, 0.30, 0.20), 0.6, 0.4, 3, 0, 0.8),
    _I("cup", "table", (0.07, 0.07, 0.08), (0.10, 0.10, 0.12), 1.0, 0.6, 6, 0, 0.7),
    _I("board", "table", (0.30, 0.02, 0.20), (0.45, 0.03, 0.30), 0.4, 0.0, 1, 0, 0.5),
)
_KITCHEN_FLOOR = (
    _I("fridge", "floor_wall", (0.60, 0.60, 1.70), (0.75, 0.70, 2.00), 0.6, 0.0, 1, 2, 0.9, FURNITURE),
    _I("chair", "floor", (0.42, 0.42, 0.80), (0.50, 0.50, 0.95), 1.0, 0.7, 4, 0, 0.9, FURNITURE),
    _I("bin", "floor", (0.28, 0.28, 0.40), (0.38, 0.38, 0.65), 0.5, 0.0, 1, 0, 0.7),
    _I("oven", "floor_wall", (0.58, 0.58, 0.85), (0.62, 0.62, 0.92), 0.4, 0.0, 1, 2, 0.8, FURNITURE),
)
_KITCHEN_WALL = _WALL_COMMON + (
    _I("wall_cabinet", "wall_high", (0.50, 0.32, 0.60), (0.90, 0.38, 0.80), 1.2, 0.8, 4, 1, 0.7, WALL_ITEM),
    _I("towel", "wall", (0.25, 0.02, 0.35), (0.40, 0.03, 0.50), 0.4, 0.0, 1, 0, 0.5, WALL_ITEM),
)
_LIVING_TOP = (
    _I("book", "table", (0.15, 0.03, 0.20), (0.25, 0.06, 0.30), 0.8, 0.6, 6, 0, 0.6),
    _I("vase", "table", (0.10, 0.10, 0.20), (0.20, 0.20, 0.45), 0.6, 0.2, 2, 0, 0.8),
    _I("remote", "table", (0.05, 0.18, 0.02), (0.06, 0.22, 0.03), 0.4, 0.0, 1, 0, 0.4),
    _I("bowl", "table", (0.18, 0.18, 0.08), (0.30, 0.30, 0.12), 0.5, 0.0, 1, 0, 0.7),
    _I("candle", "table", (0.06, 0.06, 0.10), (0.10, 0.10, 0.25), 0.5, 0.7, 4, 0, 0.6),
    _I("frame", "table", (0.15, 0.03, 0.20), (0.25, 0.04, 0.30), 0.5, 0.5, 3, 0, 0.7),
    _I("tv", "table", (0.90, 0.08, 0.55), (1.30, 0.10, 0.80), 0.5, 0.0, 1, 1, 0.95),
)
_LIVING_FLOOR = (
    _I("sofa", "floor_wall", (1.60, 0.85, 0.75), (2.30, 1.00, 0.95), 0.9, 0.0, 1, 4, 0.9, FURNITURE),
    _I("armchair", "floor", (0.75, 0.75, 0.80), (0.95, 0.90, 1.00), 0.8, 0.5, 2, 2, 0.9, FURNITURE),
    _I("shelf", "floor_wall", (0.80, 0.30, 1.20), (1.40, 0.40, 2.00), 0.7, 0.2, 2, 4, 0.7, FURNITURE),
    _I("plant", "floor", (0.30, 0.30, 0.60), (0.60, 0.60, 1.50), 0.6, 0.3, 2, 0, 0.8),
    _I("lamp", "floor", (0.30, 0.30, 1.40), (0.45, 0.45, 1.80), 0.5, 0.0, 1, 0, 0.7),
    _I("cushion", "floor", (0.40, 0.40, 0.15), (0.55, 0.55, 0.25), 0.5, 0.7, 4, 0, 0.6),
    _I("rug", "floor_flat", (1.20, 0.80, 0.01), (2.40, 1.80, 0.02), 0.5, 0.0, 1, 0, 0.3, REGION),
)
_TABLETOP_TOP = (
    _I("piece", "table", (0.03, 0.03, 0.05), (0.06, 0.06, 0.11), 1.4, 0.95, 12, 0, 0.6),
    _I("head", "table", (0.14, 0.16, 0.20), (0.18, 0.20, 0.26), 0.8, 0.7, 4, 0, 0.9),
    _I("pumpkin", "table", (0.18, 0.18, 0.14), (0.30, 0.30, 0.24), 0.5, 0.4, 3, 0, 0.9),
    _I("board", "table", (0.30, 0.30, 0.02), (0.45, 0.45, 0.04), 0.5, 0.0, 1, 0, 0.5),
    _I("book", "table", (0.15, 0.03, 0.20), (0.25, 0.07, 0.30), 0.7, 0.6, 5, 0, 0.6),
    _I("box", "table", (0.10, 0.10, 0.06), (0.30, 0.25, 0.20), 0.8, 0.4, 3, 0, 0.8),
    _I("mug", "table", (0.07, 0.07, 0.09), (0.10, 0.10, 0.12), 0.6, 0.5, 3, 0, 0.7),
)
_CORRIDOR_WALL = (
    _I("door", "floor_wall", (0.80, 0.04, 1.95), (0.95, 0.06, 2.10), 1.4, 0.4, 3, 1, 0.5, REGION),
    _I("notice", "wall", (0.50, 0.02, 0.40), (1.20, 0.03, 0.90), 0.9, 0.3, 3, 0, 0.5, REGION),
    _I("extinguisher", "wall", (0.15, 0.15, 0.45), (0.20, 0.20, 0.60), 0.6, 0.0, 1, 0, 0.9, WALL_ITEM),
    _I("radiator", "wall", (0.80, 0.08, 0.45), (1.40, 0.12, 0.65), 0.6, 0.5, 3, 0, 0.6, WALL_ITEM),
    _I("sign", "wall_high", (0.25, 0.02, 0.12), (0.40, 0.03, 0.20), 0.5, 0.5, 3, 0, 0.7, WALL_ITEM),
    _I("switch", "wall", (0.08, 0.02, 0.08), (0.12, 0.03, 0.12), 0.4, 0.0, 1, 0, 0.3, WALL_ITEM),
    _I("window", "wall", (0.80, 0.02, 0.90), (1.40, 0.04, 1.30), 0.5, 0.5, 3, 2, 0.4, REGION),
)
_CORRIDOR_FLOOR = (
    _I("bin", "floor_wall", (0.28, 0.28, 0.40), (0.38, 0.38, 0.65), 0.6, 0.0, 1, 0, 0.7),
    _I("plant", "floor_wall", (0.30, 0.30, 0.60), (0.55, 0.55, 1.40), 0.5, 0.0, 1, 0, 0.8),
    _I("chair", "floor_wall", (0.45, 0.45, 0.80), (0.55, 0.55, 0.95), 0.8, 0.8, 4, 0, 0.9, FURNITURE),
    _I("cabinet", "floor_wall", (0.40, 0.40, 0.90), (0.80, 0.50, 1.60), 0.6, 0.3, 2, 2, 0.8, FURNITURE),
    _I("carton", "floor_wall", (0.30, 0.25, 0.25), (0.60, 0.45, 0.45), 0.5, 0.5, 3, 0, 0.7),
)
_STAIRS_FLOOR = (
    _I("plant", "floor", (0.30, 0.30, 0.60), (0.50, 0.50, 1.20), 0.6, 0.0, 1, 0, 0.8),
    _I("carton", "floor", (0.30, 0.25, 0.25), (0.60, 0.45, 0.45), 0.6, 0.5, 3, 0, 0.7),
    _I("bin", "floor", (0.28, 0.28, 0.40), (0.38, 0.38, 0.65), 0.4, 0.0, 1, 0, 0.7),
    _I("shoes", "floor", (0.25, 0.30, 0.10), (0.30, 0.33, 0.14), 0.4, 0.7, 4, 0, 0.5),
)


@dataclass(frozen=True)
class FamilySpec:
    """Ranges of one scene family (each graph draws its own values: domain randomisation)."""

    name: str
    room_x: tuple[float, float]  # room size along x, metres
    room_y: tuple[float, float]
    room_h: tuple[float, float]
    num_objects: tuple[int, int]  # target number of objects (clusters count member by member)
    num_supports: tuple[int, int]  # desks, counters, coffee tables
    support_height: tuple[float, float]
    support_size: tuple[tuple[float, float], tuple[float, float]]  # ((w_lo, w_hi), (d_lo, d_hi))
    support_at_wall: float  # probability that a support stands against a wall
    top_items: tuple[Item, ...]
    floor_items: tuple[Item, ...]
    wall_items: tuple[Item, ...]
    share: tuple[float, float, float]  # expected shares of objects on supports / floor / walls
    cam_height: tuple[float, float]  # camera centre height (above the floor under the camera)
    cam_distance: tuple[float, float]  # typical distance to the look-at target


FAMILIES: dict[str, FamilySpec] = {
    "office": FamilySpec("office", (3.0, 5.0), (3.0, 5.5), (2.5, 3.0), (22, 40), (1, 3), (0.70, 0.78),
                         ((1.2, 1.8), (0.6, 0.8)), 0.8, _DESK_OBJECTS, _OFFICE_FLOOR, _OFFICE_WALL,
                         (0.5, 0.3, 0.2), (1.1, 1.8), (1.0, 2.8)),
    "kitchen": FamilySpec("kitchen", (2.8, 4.5), (3.0, 5.0), (2.4, 2.8), (22, 40), (1, 3), (0.86, 0.94),
                          ((1.5, 3.0), (0.58, 0.65)), 0.85, _KITCHEN_TOP, _KITCHEN_FLOOR, _KITCHEN_WALL,
                          (0.55, 0.2, 0.25), (1.2, 1.8), (0.9, 2.5)),
    "living": FamilySpec("living", (3.5, 5.0), (3.5, 5.5), (2.5, 3.0), (20, 35), (1, 2), (0.40, 0.50),
                         ((0.8, 1.4), (0.5, 0.8)), 0.3, _LIVING_TOP, _LIVING_FLOOR, _WALL_COMMON,
                         (0.35, 0.45, 0.2), (1.0, 1.7), (1.0, 2.6)),
    "tabletop": FamilySpec("tabletop", (3.0, 4.0), (3.0, 4.0), (2.4, 2.8), (24, 40), (1, 1), (0.70, 0.80),
                           ((1.2, 2.0), (0.7, 1.0)), 0.0, _TABLETOP_TOP, _OFFICE_FLOOR, _WALL_COMMON,
                           (0.8, 0.1, 0.1), (1.0, 1.6), (0.5, 1.4)),
    "corridor": FamilySpec("corridor", (1.8, 2.6), (6.0, 10.0), (2.4, 3.0), (18, 32), (0, 0), (0.7, 0.8),
                           ((1.0, 1.5), (0.5, 0.7)), 1.0, _DESK_OBJECTS, _CORRIDOR_FLOOR, _CORRIDOR_WALL,
                           (0.0, 0.4, 0.6), (1.3, 1.8), (1.5, 4.0)),
    "stairs": FamilySpec("stairs", (2.5, 3.5), (5.0, 7.0), (4.2, 5.0), (16, 30), (0, 0), (0.7, 0.8),
                         ((1.0, 1.5), (0.5, 0.7)), 1.0, _DESK_OBJECTS, _STAIRS_FLOOR, _WALL_COMMON,
                         (0.0, 0.5, 0.5), (1.2, 1.7), (1.0, 3.0)),
}
FAMILY_NAMES = tuple(FAMILIES)


@dataclass(frozen=True)
class SceneParams:
    """Per-graph scene randomisation (drawn by :mod:`prago_cli.lab.synth.graphs` for its regime)."""

    object_scale: float = 1.0  # multiplies the family's object count
    cluster_scale: float = 1.0  # multiplies the catalogue's cluster probabilities
    texture_median: float = 12.0  # keypoints on 0.1 m^2 of object surface (median of a lognormal)
    texture_sigma: float = 0.9  # spread of the texture lognormal (per object)
    texture_max: int = 80  # most keypoints on one object
    structure_density: float = 3.0  # keypoints per m^2 of floor and walls
    region_density: float = 40.0  # keypoints per m^2 of posters, windows, doors, rugs
    num_trajectories: int = 3  # handheld sequences recorded in the scene
    duration_s: tuple[float, float] = (20.0, 60.0)  # length of a sequence
    pause_prob: float = 0.3  # chance that the camera stands (and pans) from one keyframe to the next


@dataclass
class Trajectory:
    """A handheld sequence: Catmull-Rom splines of the camera centre and the look-at target, and roll."""

    key_times: np.ndarray  # (K,) seconds, uniform
    key_pos: np.ndarray  # (K, 3) camera centres
    key_target: np.ndarray  # (K, 3) look-at points
    key_roll: np.ndarray  # (K,) radians
    duration: float

    def poses(self, times: np.ndarray) -> np.ndarray:
        """(T,) times -> (T, 4, 4) ``world_from_cam`` (OpenCV camera axes), no jitter."""
        times = np.clip(np.asarray(times, dtype=np.float64), 0.0, self.duration)
        pos = _catmull_rom(self.key_times, self.key_pos, times)
        tgt = _catmull_rom(self.key_times, self.key_target, times)
        roll = np.interp(times, self.key_times, self.key_roll)
        return np.stack([look_at_world_from_cam(p, q, r) for p, q, r in zip(pos, tgt, roll)])


@dataclass
class Scene:
    """Entities (oriented boxes), texture points and trajectories of one simulated room."""

    family: str
    room: np.ndarray  # (3,) Lx, Ly, H
    centre: np.ndarray  # (N, 3)
    half: np.ndarray  # (N, 3) half sizes along the local axes
    yaw: np.ndarray  # (N,) rotation about world z
    kind: np.ndarray  # (N,) int, see KIND_NAMES
    occluder: np.ndarray  # (N,) bool: drawn into the z-buffer
    flat: np.ndarray  # (N,) bool: supports and flat regions, drawn before what stands on them
    proxy: np.ndarray  # (N,) int: entity whose z-buffer cells tell this one's visibility (self, parent, table top)
    cluster: np.ndarray  # (N,) int, -1 when alone; members share a texture
    objectness: np.ndarray  # (N,) propensity of a detector to fire on it
    names: list[str]  # (N,) catalogue names
    point_xyz: np.ndarray  # (P, 3) texture points
    point_normal: np.ndarray  # (P, 3) outward normals (room structure: into the room)
    point_owner: np.ndarray  # (P,) entity index, -1 for room structure
    point_local: np.ndarray  # (P,) index in the owner's texture pattern (-1 structure): look-alikes share it
    entity_points: np.ndarray  # (N, 2) [start, count] of each entity's points in the point arrays
    trajectories: list[Trajectory] = field(default_factory=list)
    focus: np.ndarray = field(default_factory=lambda: np.zeros(3))  # the region the sequences revolve around
    stairs: tuple[float, float, float, int] | None = None  # (y0, run, rise, steps) of a staircase along +y

    @property
    def num_entities(self) -> int:
        return int(len(self.centre))

    def corners(self) -> np.ndarray:
        """(N, 8, 3) world corners of every entity box."""
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        R = np.zeros((len(c), 3, 3))
        R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1], R[:, 2, 2] = c, -s, s, c, 1.0
        local = _SIGNS[None] * self.half[:, None, :]
        return np.einsum("nij,nkj->nki", R, local) + self.centre[:, None, :]

    def floor_height(self, xy: np.ndarray) -> np.ndarray:
        """Height of the walkable surface under (..., 2) positions (0 outside a staircase)."""
        xy = np.asarray(xy, dtype=np.float64)
        if self.stairs is None:
            return np.zeros(xy.shape[:-1])
        y0, run, rise, n = self.stairs
        k = np.floor((xy[..., 1] - y0) / run) + 1.0
        return np.clip(k, 0.0, float(n)) * rise


# ------------------------------------------------------------------------------------------- geometry


def look_at_world_from_cam(centre: np.ndarray, target: np.ndarray, roll: float = 0.0) -> np.ndarray:
    """4x4 ``world_from_cam`` of an OpenCV camera (x right, y down, z forward) at ``centre`` looking at ``target``.

    The pitch is limited to 80 degrees so that the world's up direction always fixes the roll.
    """
    z = np.asarray(target, float) - np.asarray(centre, float)
    n = np.linalg.norm(z)
    z = z / n if n > 1e-9 else np.array([1.0, 0.0, 0.0])
    horiz = math.hypot(z[0], z[1])
    if horiz < math.cos(math.radians(80.0)):
        h = z[:2] / horiz if horiz > 1e-9 else np.array([1.0, 0.0])
        pitch = math.copysign(math.radians(80.0), z[2])
        z = np.r_[h * math.cos(pitch), math.sin(pitch)]
    x = np.cross(z, UP)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    if roll:
        c, s = math.cos(roll), math.sin(roll)
        x, y = c * x + s * y, -s * x + c * y
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, centre
    return T


def _catmull_rom(key_t: np.ndarray, key_v: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Uniform Catmull-Rom spline through ``key_v`` (K, D) at times ``key_t`` (uniform), sampled at ``t``."""
    K = len(key_t)
    if K == 1:
        return np.repeat(key_v, len(t), axis=0)
    dt = key_t[1] - key_t[0]
    P = np.concatenate([key_v[:1], key_v, key_v[-1:]], axis=0)
    u = np.clip((t - key_t[0]) / dt, 0.0, K - 1 - 1e-9)
    k = np.floor(u).astype(np.int64)
    s = (u - k)[:, None]
    p0, p1, p2, p3 = P[k], P[k + 1], P[k + 2], P[k + 3]
    return 0.5 * (2 * p1 + (p2 - p0) * s + (2 * p0 - 5 * p1 + 4 * p2 - p3) * s**2 + (3 * p1 - p0 - 3 * p2 + p3) * s**3)


# ------------------------------------------------------------------------------------------- building


class _Builder:
    """Accumulates entities while a scene is laid out."""

    def __init__(self) -> None:
        self.rows: list[dict] = []
        self.floor_discs: list[tuple[float, float, float]] = []  # (x, y, radius) of what stands on the floor
        self.wall_spans: dict[int, list[tuple[float, float, float, float]]] = {0: [], 1: [], 2: [], 3: []}

    def add(self, name: str, centre, half, yaw: float, kind: int, objectness: float, cluster: int = -1,
            occluder: bool = True, flat: bool = False, proxy: int | None = None, texture: int = -1,
            textured: bool = True) -> int:
        k = len(self.rows)
        self.rows.append(dict(name=name, centre=np.asarray(centre, float), half=np.asarray(half, float), yaw=float(yaw),
                              kind=kind, objectness=float(objectness), cluster=cluster, occluder=occluder, flat=flat,
                              proxy=k if proxy is None else proxy, texture=texture, textured=textured))
        return k


def _rand(rng: np.random.Generator, lo, hi) -> np.ndarray:
    return np.array([lo[0], lo[1], lo[2]]) + rng.random(3) * (np.array([hi[0], hi[1], hi[2]]) - np.array([lo[0], lo[1], lo[2]]))


def _free_on_floor(b: _Builder, x: float, y: float, r: float) -> bool:
    return all((x - a) ** 2 + (y - c) ** 2 > (r + q) ** 2 for a, c, q in b.floor_discs)


def _wall_frame(wall: int, room: np.ndarray) -> tuple[np.ndarray, np.ndarray, float, float]:
    """Wall ``wall`` (0: y=0, 1: x=Lx, 2: y=Ly, 3: x=0): (origin, direction along it, length, yaw facing inwards).

    The yaw makes an entity's local +y axis point into the wall (its front, local -y, faces the room).
    """
    Lx, Ly = room[0], room[1]
    if wall == 0:
        return np.array([0.0, 0.0]), np.array([1.0, 0.0]), Lx, math.pi
    if wall == 1:
        return np.array([Lx, 0.0]), np.array([0.0, 1.0]), Ly, -math.pi / 2
    if wall == 2:
        return np.array([Lx, Ly]), np.array([-1.0, 0.0]), Lx, 0.0
    return np.array([0.0, Ly]), np.array([0.0, -1.0]), Ly, math.pi / 2


def _inward(wall: int) -> np.ndarray:
    return {0: np.array([0.0, 1.0]), 1: np.array([-1.0, 0.0]), 2: np.array([0.0, -1.0]), 3: np.array([1.0, 0.0])}[wall]


_CUM_WEIGHTS: dict[int, np.ndarray] = {}


def _pick(rng: np.random.Generator, items: tuple[Item, ...]) -> Item:
    cum = _CUM_WEIGHTS.get(id(items))
    if cum is None:
        w = np.array([it.weight for it in items])
        cum = _CUM_WEIGHTS.setdefault(id(items), np.cumsum(w / w.sum()))
    return items[min(int(np.searchsorted(cum, rng.random(), side="right")), len(items) - 1)]


def _cluster_size(rng: np.random.Generator, item: Item, params: SceneParams) -> int:
    if item.cluster_max <= 1 or rng.random() >= min(1.0, item.cluster_p * params.cluster_scale):
        return 1
    return int(rng.integers(2, item.cluster_max + 1))


def _add_parts(b: _Builder, rng: np.random.Generator, parent: int, item: Item) -> None:
    """Sub-boxes on the front face of ``parent`` (drawers, doors, cushions, screens): detectable, not occluding."""
    if item.parts <= 0:
        return
    row = b.rows[parent]
    h = row["half"]
    n = int(rng.integers(0, item.parts + 1))
    for _ in range(n):
        fw, fh = rng.uniform(0.3, 0.9), rng.uniform(0.15, 0.5)
        u = rng.uniform(-(1 - fw), 1 - fw) * h[0]
        v = rng.uniform(-(1 - fh), 1 - fh) * h[2]
        local = np.array([u, -h[1] - 0.005, v])
        c, s = math.cos(row["yaw"]), math.sin(row["yaw"])
        centre = row["centre"] + np.array([c * local[0] - s * local[1], s * local[0] + c * local[1], local[2]])
        b.add(item.name + "_part", centre, [fw * h[0], 0.006, fh * h[2]], row["yaw"], PART, 0.5 * item.objectness,
              occluder=False, proxy=parent, textured=False)


def _place_support(b: _Builder, rng: np.random.Generator, spec: FamilySpec, room: np.ndarray, central: bool = False) -> int | None:
    w, d = rng.uniform(*spec.support_size[0]), rng.uniform(*spec.support_size[1])
    top = rng.uniform(*spec.support_height)
    for _ in range(20):
        if not central and rng.random() < spec.support_at_wall:
            wall = int(rng.integers(4))
            origin, along, length, yaw = _wall_frame(wall, room)
            if length < w + 0.4:
                continue
            s = rng.uniform(0.2 + w / 2, length - 0.2 - w / 2)
            xy = origin + along * s + _inward(wall) * (d / 2 + 0.01)
        else:
            yaw = float(rng.choice([0.0, math.pi / 2]))
            span = np.array([w, d]) if yaw == 0.0 else np.array([d, w])
            if central:
                xy = room[:2] / 2 + rng.uniform(-0.3, 0.3, 2)
            else:
                lo_xy = span / 2 + 0.6
                hi_xy = np.maximum(room[:2] - span / 2 - 0.6, lo_xy)
                xy = rng.uniform(lo_xy, hi_xy)
        r = 0.5 * math.hypot(w, d)
        if not _free_on_floor(b, xy[0], xy[1], r * 0.9):
            continue
        b.floor_discs.append((xy[0], xy[1], r))
        name = "counter" if spec.name == "kitchen" else "table"
        solid = spec.name == "kitchen"  # counters are solid cabinets, tables have legs
        if solid:
            k = b.add(name, [xy[0], xy[1], top / 2], [w / 2, d / 2, top / 2], yaw, FURNITURE, 0.6, flat=True)
            for _p in range(int(rng.integers(1, 4))):
                _add_parts(b, rng, k, Item("counter", "floor", (0, 0, 0), (0, 0, 0), parts=1, objectness=0.6))
            return k
        slab = b.add(name + "_top", [xy[0], xy[1], top - 0.02], [w / 2, d / 2, 0.02], yaw, SURFACE, 0.0, flat=True)
        b.add(name, [xy[0], xy[1], top / 2], [w / 2, d / 2, top / 2], yaw, FURNITURE, 0.7, occluder=False,
              proxy=slab, textured=False)
        return slab
    return None


def _place_on_support(b: _Builder, rng: np.random.Generator, support: int, item: Item, count: int,
                      cluster: int, params: SceneParams, texture_of: dict) -> int:
    row = b.rows[support]
    sc, sh, syaw = row["centre"], row["half"], row["yaw"]
    top = sc[2] + sh[2]
    base = _rand(rng, item.lo, item.hi)
    direction = rng.uniform(0, 2 * math.pi)
    step = max(base[0], base[1]) * rng.uniform(1.15, 1.8)
    start = rng.uniform(-0.8, 0.8, 2) * sh[:2]
    placed = 0
    yaw0 = syaw + rng.choice([0.0, math.pi / 2, math.pi, -math.pi / 2]) + rng.normal(0, 0.3)
    facing = rng.random() < FACING_PROB  # look-alikes facing each other (chairs at a table, chess pieces)
    tex = texture_of.setdefault(("c", cluster) if cluster >= 0 else ("e", len(b.rows)), len(texture_of))
    for m in range(count):
        size = base * rng.uniform(0.97, 1.03, 3) if count > 1 else base
        local = start + m * step * np.array([math.cos(direction), math.sin(direction)])
        if np.any(np.abs(local) > sh[:2] - 0.5 * size[:2].min()):
            continue
        c, s = math.cos(syaw), math.sin(syaw)
        xy = sc[:2] + np.array([c * local[0] - s * local[1], s * local[0] + c * local[1]])
        yaw = yaw0 + (rng.normal(0, 0.15) + (math.pi if facing and m % 2 else 0.0) if count > 1 else rng.normal(0, 0.5))
        k = b.add(item.name, [xy[0], xy[1], top + size[2] / 2], size / 2, yaw, item.kind, item.objectness,
                  cluster=cluster, texture=tex)
        _add_parts(b, rng, k, item)
        placed += 1
    return placed


def _place_on_floor(b: _Builder, rng: np.random.Generator, room: np.ndarray, item: Item, count: int,
                    cluster: int, params: SceneParams, texture_of: dict, scene_floor) -> int:
    base = _rand(rng, item.lo, item.hi)
    tex = texture_of.setdefault(("c", cluster) if cluster >= 0 else ("e", len(b.rows)), len(texture_of))
    placed = 0
    if item.place in ("floor_wall",):
        wall = int(rng.integers(4))
        origin, along, length, yaw = _wall_frame(wall, room)
        s0 = rng.uniform(0.1, max(0.2, length - 0.1 - count * base[0] * 1.2))
        for m in range(count):
            size = base * rng.uniform(0.97, 1.03, 3) if count > 1 else base
            s = s0 + m * base[0] * rng.uniform(1.05, 1.4) + size[0] / 2
            if s > length - size[0] / 2:
                break
            xy = origin + along * s + _inward(wall) * (size[1] / 2 + 0.01)
            r = 0.5 * math.hypot(size[0], size[1])
            if not _free_on_floor(b, xy[0], xy[1], r * 0.8):
                continue
            b.floor_discs.append((xy[0], xy[1], r))
            z0 = float(scene_floor(xy))
            k = b.add(item.name, [xy[0], xy[1], z0 + size[2] / 2], size / 2, yaw, item.kind, item.objectness,
                      cluster=cluster, texture=tex, flat=item.kind == REGION)
            _add_parts(b, rng, k, item)
            placed += 1
        return placed
    direction = rng.uniform(0, 2 * math.pi)
    step = max(base[0], base[1]) * rng.uniform(1.1, 1.6)
    start = rng.uniform([0.4, 0.4], room[:2] - 0.4)
    yaw0 = rng.uniform(-math.pi, math.pi)
    facing = rng.random() < FACING_PROB
    for m in range(count):
        size = base * rng.uniform(0.97, 1.03, 3) if count > 1 else base
        xy = start + m * step * np.array([math.cos(direction), math.sin(direction)])
        r = 0.5 * math.hypot(size[0], size[1])
        if np.any(xy < r + 0.05) or np.any(xy > room[:2] - r - 0.05):
            continue
        if item.place != "floor_flat" and not _free_on_floor(b, xy[0], xy[1], r * 0.8):
            continue
        if item.place != "floor_flat":
            b.floor_discs.append((xy[0], xy[1], r))
        z0 = float(scene_floor(xy))
        yaw = yaw0 + (rng.normal(0, 0.2) + (math.pi if facing and m % 2 else 0.0) if count > 1 else 0.0)
        k = b.add(item.name, [xy[0], xy[1], z0 + size[2] / 2], size / 2, yaw, item.kind, item.objectness,
                  cluster=cluster, texture=tex, flat=item.place == "floor_flat")
        _add_parts(b, rng, k, item)
        placed += 1
    return placed


def _place_on_wall(b: _Builder, rng: np.random.Generator, room: np.ndarray, item: Item, count: int,
                   cluster: int, params: SceneParams, texture_of: dict, z_floor: float = 0.0) -> int:
    base = _rand(rng, item.lo, item.hi)
    tex = texture_of.setdefault(("c", cluster) if cluster >= 0 else ("e", len(b.rows)), len(texture_of))
    wall = int(rng.integers(4))
    origin, along, length, yaw = _wall_frame(wall, room)
    if item.place == "wall_high":
        z = rng.uniform(1.5, 2.0) + base[2] / 2
    elif item.place == "floor_wall":  # doors
        z = base[2] / 2
    else:
        z = rng.uniform(0.9, 1.6) if base[2] < 1.0 else rng.uniform(0.4 + base[2] / 2, max(0.5 + base[2] / 2, 2.4 - base[2] / 2))
    z = min(z + z_floor, room[2] - base[2] / 2 - 0.05)
    s0 = rng.uniform(0.1, max(0.2, length - 0.1 - count * base[0] * 1.3))
    placed = 0
    for m in range(count):
        size = base * rng.uniform(0.97, 1.03, 3) if count > 1 else base
        s = s0 + m * base[0] * rng.uniform(1.1, 1.6) + size[0] / 2
        if s > length - size[0] / 2:
            break
        spans = b.wall_spans[wall]
        if any(abs(s - a) < (size[0] / 2 + w) and abs(z - c) < (size[2] / 2 + h) for a, w, c, h in spans):
            continue
        spans.append((s, size[0] / 2, z, size[2] / 2))
        xy = origin + along * s + _inward(wall) * (size[1] / 2 + 0.002)
        k = b.add(item.name, [xy[0], xy[1], z], size / 2, yaw, item.kind, item.objectness, cluster=cluster,
                  texture=tex, flat=item.kind == REGION)
        _add_parts(b, rng, k, item)
        placed += 1
    return placed


def _add_staircase(b: _Builder, rng: np.random.Generator, room: np.ndarray, texture_of: dict) -> tuple[float, float, float, int]:
    n = int(rng.integers(8, 15))
    rise, run = rng.uniform(0.15, 0.19), rng.uniform(0.25, 0.32)
    n = max(4, min(n, int((room[1] - 2.6) / run)))  # landings of at least 1.2 m below and above
    width = min(room[0] - 0.3, rng.uniform(1.0, 1.6))
    y0 = rng.uniform(1.2, max(1.25, room[1] - n * run - 1.3))
    x0 = rng.uniform(0.0, room[0] - width) if rng.random() < 0.5 else 0.0
    tex = texture_of.setdefault(("steps", 0), len(texture_of))  # steps look alike: one shared texture
    for k in range(n):
        h = (k + 1) * rise
        b.add("step", [x0 + width / 2, y0 + (k + 0.5) * run, h / 2], [width / 2, run / 2, h / 2], 0.0, STEP, 0.25,
              cluster=10_000, texture=tex, flat=True)
    top_y = y0 + n * run
    b.add("landing", [room[0] / 2, (top_y + room[1]) / 2, n * rise / 2], [room[0] / 2, (room[1] - top_y) / 2, n * rise / 2],
          0.0, SURFACE, 0.0, flat=True)
    # railing posts along the free side: look-alikes
    side = x0 + width + 0.03 if x0 + width < room[0] - 0.1 else x0 - 0.03
    tex_p = texture_of.setdefault(("posts", 0), len(texture_of))
    for k in range(0, n, int(rng.integers(2, 4))):
        z0 = (k + 1) * rise
        b.add("post", [side, y0 + (k + 0.5) * run, z0 + 0.45], [0.025, 0.025, 0.45], 0.0, OBJECT, 0.4,
              cluster=10_001, texture=tex_p)
    return (y0, run, rise, n)


def make_scene(family: str, rng: np.random.Generator, params: SceneParams = SceneParams()) -> Scene:
    """Lay out one room of ``family`` (a key of :data:`FAMILIES`), its texture and its trajectories."""
    if family not in FAMILIES:
        raise ValueError(f"unknown scene family {family!r} (known: {', '.join(FAMILY_NAMES)})")
    spec = FAMILIES[family]
    room = np.array([rng.uniform(*spec.room_x), rng.uniform(*spec.room_y), rng.uniform(*spec.room_h)])
    b = _Builder()
    texture_of: dict = {}
    stairs = None
    if family == "stairs":
        stairs = _add_staircase(b, rng, room, texture_of)
        y0, run, rise, n_steps = stairs

        def floor_h(xy):
            k = math.floor((xy[1] - y0) / run) + 1.0
            return min(max(k, 0.0), float(n_steps)) * rise
    else:
        def floor_h(xy):
            return 0.0

    supports = []
    n_sup = int(rng.integers(spec.num_supports[0], spec.num_supports[1] + 1))
    for s in range(n_sup):
        k = _place_support(b, rng, spec, room, central=(family == "tabletop"))
        if k is not None:
            supports.append(k)
    target = max(4, int(round(rng.integers(spec.num_objects[0], spec.num_objects[1] + 1) * params.object_scale)))
    share = np.array(spec.share, dtype=float)
    if not supports:
        share[0] = 0.0
    share /= share.sum()
    placed, cluster_id, tries = 0, 0, 0
    while placed < target and tries < 4 * target:
        tries += 1
        where = int(rng.choice(3, p=share))
        items = (spec.top_items, spec.floor_items, spec.wall_items)[where]
        item = _pick(rng, items)
        count = min(_cluster_size(rng, item, params), max(1, target - placed + 1))
        cl = cluster_id if count > 1 else -1
        if count > 1:
            cluster_id += 1
        if where == 0:
            placed += _place_on_support(b, rng, supports[int(rng.integers(len(supports)))], item, count, cl, params, texture_of)
        elif where == 1:
            placed += _place_on_floor(b, rng, room, item, count, cl, params, texture_of, floor_h)
        else:
            zf = 0.0
            placed += _place_on_wall(b, rng, room, item, count, cl, params, texture_of, zf)

    rows = b.rows
    N = len(rows)
    centre = np.array([r["centre"] for r in rows]).reshape(N, 3)
    half = np.array([r["half"] for r in rows]).reshape(N, 3)
    yaw = np.array([r["yaw"] for r in rows])
    scene = Scene(
        family=family, room=room, centre=centre, half=half, yaw=yaw,
        kind=np.array([r["kind"] for r in rows], dtype=np.int64),
        occluder=np.array([r["occluder"] for r in rows], dtype=bool),
        flat=np.array([r["flat"] for r in rows], dtype=bool),
        proxy=np.array([r["proxy"] for r in rows], dtype=np.int64),
        cluster=np.array([r["cluster"] for r in rows], dtype=np.int64),
        objectness=np.array([r["objectness"] for r in rows]),
        names=[r["name"] for r in rows],
        point_xyz=np.zeros((0, 3)), point_normal=np.zeros((0, 3)), point_owner=np.zeros(0, np.int64),
        point_local=np.zeros(0, np.int64), entity_points=np.zeros((N, 2), np.int64), stairs=stairs,
    )
    _add_groups_and_stuff(scene, rng)
    _add_texture(scene, rows, rng, params)
    scene.focus = _choose_focus(scene, rng)
    scene.trajectories = [make_trajectory(scene, rng, params) for _ in range(params.num_trajectories)]
    return scene


def _append_entities(scene: Scene, centre, half, kind: int, objectness, names: list[str]) -> None:
    m = len(centre)
    if m == 0:
        return
    N = scene.num_entities
    scene.centre = np.concatenate([scene.centre, np.asarray(centre, float).reshape(m, 3)])
    scene.half = np.concatenate([scene.half, np.asarray(half, float).reshape(m, 3)])
    scene.yaw = np.concatenate([scene.yaw, np.zeros(m)])
    scene.kind = np.concatenate([scene.kind, np.full(m, kind, np.int64)])
    scene.occluder = np.concatenate([scene.occluder, np.zeros(m, bool)])
    scene.flat = np.concatenate([scene.flat, np.ones(m, bool)])
    scene.proxy = np.concatenate([scene.proxy, np.arange(N, N + m)])
    scene.cluster = np.concatenate([scene.cluster, np.full(m, -1, np.int64)])
    scene.objectness = np.concatenate([scene.objectness, np.asarray(objectness, float).reshape(m)])
    scene.names += names
    scene.entity_points = np.concatenate([scene.entity_points, np.zeros((m, 2), np.int64)])


def _add_groups_and_stuff(scene: Scene, rng: np.random.Generator) -> None:
    """Detection-only entities: 3D groups of neighbouring entities and patches of wall or floor.

    Proposal generators fire on boxes that take in several neighbouring objects, or on background
    regions; defining them in 3D makes the same group or patch come out in every view that sees it,
    so the oracle can match it, as it does on real data.
    """
    det = np.flatnonzero((scene.objectness > 0) & np.isin(scene.kind, (OBJECT, FURNITURE, WALL_ITEM, REGION)))
    corners = scene.corners()
    if len(det) >= 2:
        d = np.linalg.norm(scene.centre[det][:, None] - scene.centre[det][None], axis=-1)
        seeds = rng.choice(len(det), size=len(det), replace=False)
        cen, hal, seen = [], [], set()
        for s_ in seeds:
            k = int(rng.integers(2, 7))
            nb = np.argsort(d[s_])[:k]
            nb = nb[d[s_, nb] < 1.5]
            key = tuple(sorted(det[nb].tolist()))
            if len(nb) < 2 or key in seen:
                continue
            seen.add(key)
            pts = corners[det[nb]].reshape(-1, 3)
            lo, hi = pts.min(0), pts.max(0)
            cen.append((lo + hi) / 2)
            hal.append((hi - lo) / 2)
        _append_entities(scene, cen, hal, GROUP, rng.uniform(0.15, 0.4, len(cen)), ["group"] * len(cen))
    L = scene.room
    n = int(rng.integers(6, 13))
    cen, hal = [], []
    for _ in range(n):
        w, h = rng.uniform(0.4, 2.0), rng.uniform(0.4, 1.6)
        wall = int(rng.integers(5))
        if wall == 4:  # floor patch
            c = np.array([rng.uniform(w / 2, max(w / 2, L[0] - w / 2)), rng.uniform(h / 2, max(h / 2, L[1] - h / 2)), 0.005])
            c[2] = float(scene.floor_height(c[:2])) + 0.005
            cen.append(c)
            hal.append([w / 2, h / 2, 0.005])
            continue
        origin, along, length, _yaw = _wall_frame(wall, L)
        s_ = rng.uniform(0, length)
        z = rng.uniform(h / 2, max(h / 2, L[2] - h / 2))
        xy = origin + along * s_ + _inward(wall) * 0.005
        ext = np.abs(along) * w / 2 + np.abs(_inward(wall)) * 0.005
        cen.append([xy[0], xy[1], z])
        hal.append([ext[0], ext[1], h / 2])
    _append_entities(scene, cen, hal, STUFF, rng.uniform(0.05, 0.25, len(cen)), ["stuff"] * len(cen))


def _add_texture(scene: Scene, rows: list[dict], rng: np.random.Generator, params: SceneParams) -> None:
    """Texture points: one pattern per texture id (shared by look-alikes), plus floor and wall points.

    A pattern lives on the unit box: each point has a face (axis, side) and two coordinates in [-1, 1]
    on it, so every member of a cluster instantiates it at its own size (point k of one look-alike has a
    twin k on every other member).
    """
    N = scene.num_entities
    textured = np.array([r["textured"] for r in rows] + [False] * (N - len(rows)), dtype=bool)
    tex_key = np.array([r["texture"] if r["texture"] >= 0 else -(k + 1) for k, r in enumerate(rows)] + [0] * (N - len(rows)))
    ents = np.flatnonzero(textured)
    _, rep_pos, tex_of = np.unique(tex_key[ents], return_index=True, return_inverse=True)
    reps = ents[rep_pos]  # one entity per texture
    h = scene.half[reps]
    kind = scene.kind[reps]
    region = kind == REGION
    # face areas (axis a, side s) -> index 2 a + (s > 0)
    fa = np.stack([4 * h[:, 1] * h[:, 2]] * 2 + [4 * h[:, 0] * h[:, 2]] * 2 + [4 * h[:, 0] * h[:, 1]] * 2, axis=1)
    allowed = np.ones_like(fa, dtype=bool)
    allowed[:, 4] = ~(~region & (kind != WALL_ITEM))  # no points under what stands on something
    allowed[region] = False
    allowed[region, 2] = True  # regions: the front face (local -y) only
    fa = fa * allowed
    total_area = fa.sum(1)
    med = params.texture_median * np.sqrt(total_area / 0.1)
    n = np.round(rng.lognormal(np.log(np.maximum(med, 0.5)), params.texture_sigma))
    big = np.isin(kind, (SURFACE, STEP, FURNITURE))  # large surfaces: the cap grows with them
    n = np.where(big, np.minimum(n, 3 * params.texture_max), np.minimum(n, params.texture_max))
    n_reg = np.minimum(rng.poisson(params.region_density * fa[:, 2] * rng.lognormal(0.0, 0.5, len(reps))), 3 * params.texture_max)
    n = np.where(region, n_reg, n).astype(np.int64)
    P = int(n.sum())
    t_of_p = np.repeat(np.arange(len(reps)), n)
    cum = np.cumsum(fa / np.maximum(total_area, 1e-12)[:, None], axis=1)
    face = np.minimum((rng.random(P)[:, None] > cum[t_of_p]).sum(1), 5)
    uv = rng.uniform(-1.0, 1.0, (P, 2))
    p_start = np.r_[0, np.cumsum(n)]
    # instantiate every textured entity
    cnt = n[tex_of]
    Q = int(cnt.sum())
    ent_q = np.repeat(ents, cnt)
    first = np.repeat(p_start[tex_of], cnt)
    local_idx = np.arange(Q) - np.repeat(np.r_[0, np.cumsum(cnt)][:-1], cnt)
    pat = first + local_idx
    f = face[pat]
    a = f // 2
    sgn = np.where(f % 2 == 1, 1.0, -1.0)
    others = np.array([[1, 2], [0, 2], [0, 1]])[a]
    coef = np.zeros((Q, 3))
    rows_q = np.arange(Q)
    coef[rows_q, a] = sgn
    coef[rows_q, others[:, 0]] = uv[pat, 0]
    coef[rows_q, others[:, 1]] = uv[pat, 1]
    nrm_l = np.zeros((Q, 3))
    nrm_l[rows_q, a] = sgn
    loc = coef * scene.half[ent_q]
    c, sn = np.cos(scene.yaw[ent_q]), np.sin(scene.yaw[ent_q])
    world = np.stack([c * loc[:, 0] - sn * loc[:, 1], sn * loc[:, 0] + c * loc[:, 1], loc[:, 2]], axis=1) + scene.centre[ent_q]
    nrm_w = np.stack([c * nrm_l[:, 0] - sn * nrm_l[:, 1], sn * nrm_l[:, 0] + c * nrm_l[:, 1], nrm_l[:, 2]], axis=1)
    xyz, nrm, owner, local = [world], [nrm_w], [ent_q.astype(np.int64)], [local_idx.astype(np.int64)]
    start = np.zeros((N, 2), dtype=np.int64)
    start[ents, 0] = np.r_[0, np.cumsum(cnt)][:-1]
    start[ents, 1] = cnt
    # room structure: floor and the four walls, normals into the room
    L = scene.room
    planes = [  # (origin, u, v, normal, u_len, v_len)
        (np.zeros(3), np.array([1.0, 0, 0]), np.array([0, 1.0, 0]), np.array([0, 0, 1.0]), L[0], L[1]),
        (np.zeros(3), np.array([1.0, 0, 0]), np.array([0, 0, 1.0]), np.array([0, 1.0, 0]), L[0], L[2]),
        (np.array([0, L[1], 0]), np.array([1.0, 0, 0]), np.array([0, 0, 1.0]), np.array([0, -1.0, 0]), L[0], L[2]),
        (np.zeros(3), np.array([0, 1.0, 0]), np.array([0, 0, 1.0]), np.array([1.0, 0, 0]), L[1], L[2]),
        (np.array([L[0], 0, 0]), np.array([0, 1.0, 0]), np.array([0, 0, 1.0]), np.array([-1.0, 0, 0]), L[1], L[2]),
    ]
    for o, u, v, n, lu, lv in planes:
        m = int(rng.poisson(params.structure_density * lu * lv))
        if m == 0:
            continue
        a = rng.uniform(0, lu, m)
        bb = rng.uniform(0, lv, m)
        p = o + a[:, None] * u + bb[:, None] * v + 0.001 * n
        if scene.stairs is not None and n[2] > 0.5:  # the floor under the staircase is covered by the steps
            p[:, 2] = scene.floor_height(p[:, :2]) + 0.001
        xyz.append(p)
        nrm.append(np.broadcast_to(n, (m, 3)).copy())
        owner.append(np.full(m, -1, dtype=np.int64))
        local.append(np.full(m, -1, dtype=np.int64))
    scene.point_xyz = np.concatenate(xyz) if xyz else np.zeros((0, 3))
    scene.point_normal = np.concatenate(nrm) if nrm else np.zeros((0, 3))
    scene.point_owner = np.concatenate(owner) if owner else np.zeros(0, np.int64)
    scene.point_local = np.concatenate(local) if local else np.zeros(0, np.int64)
    scene.entity_points = start


# ------------------------------------------------------------------------------------------- trajectories


def _interest(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """Points a person filming the scene looks at (entity centres) and their weights."""
    det = (scene.objectness > 0) & ~np.isin(scene.kind, (PART, GROUP, STUFF))
    pts = scene.centre[det]
    size = np.linalg.norm(scene.half[det], axis=1)
    w = scene.objectness[det] * np.sqrt(np.maximum(size, 0.02))
    w = np.where(scene.kind[det] == OBJECT, 2.0 * w, w)
    if len(pts) == 0:
        return scene.room[None] / 2, np.ones(1)
    return pts, w / w.sum()


def _choose_focus(scene: Scene, rng: np.random.Generator) -> np.ndarray:
    """The scene's region of interest: a point where detectable entities are dense (weighted draw)."""
    pts, w = _interest(scene)
    d = np.linalg.norm(pts[:, None] - pts[None], axis=-1)
    density = (w[None] * (d < 1.2)).sum(1)
    p = density**2 / (density**2).sum()
    return pts[int(rng.choice(len(pts), p=p))].copy()


def _camera_positions(scene: Scene, rng: np.random.Generator, spec: FamilySpec, targets: np.ndarray, focus: np.ndarray,
                      heading: float, blockers: np.ndarray) -> np.ndarray:
    """Camera centres (K, 3) filming ``targets`` (K, 3) from about the direction ``heading`` (radians).

    ``blockers`` are the entities a person cannot stand in (indices); per keyframe 16 candidates are drawn
    and the first one outside them is taken.
    """
    L = scene.room
    lo = np.array([0.35, 0.35])
    hi = L[:2] - 0.35
    K, m = len(targets), 16
    if scene.family == "corridor":
        xy = np.stack([rng.uniform(0.35 * L[0], 0.65 * L[0], (K, m)), rng.uniform(0.3, L[1] - 0.3, (K, m))], axis=2)
    else:
        spread = 0.6 if scene.family == "tabletop" else 0.45
        ang = heading + rng.normal(0.0, spread, (K, m))
        r = rng.uniform(*spec.cam_distance, (K, m))
        base = np.broadcast_to(focus[:2], (K, 2)) if scene.family == "tabletop" else targets[:, :2]
        xy = np.clip(base[:, None] + r[..., None] * np.stack([np.cos(ang), np.sin(ang)], axis=2), lo, hi)
    if scene.family != "stairs" and len(blockers):
        d = np.abs(xy[:, :, None] - scene.centre[None, None, blockers, :2])  # (K, m, B, 2)
        inside = np.all(d < 0.9 * scene.half[None, None, blockers, :2], axis=3).any(2)
    else:
        inside = np.zeros((K, m), dtype=bool)
    first = np.argmax(~inside, axis=1)
    pick = xy[np.arange(K), first]
    none = inside.all(1)
    pick[none] = L[:2] / 2
    z = scene.floor_height(pick) + rng.uniform(*spec.cam_height, K)
    if scene.family == "tabletop":
        z = np.maximum(z, float(focus[2]) + 0.25)
    return np.c_[pick, np.minimum(z, L[2] - 0.2)]


def make_trajectory(scene: Scene, rng: np.random.Generator, params: SceneParams = SceneParams()) -> Trajectory:
    """A handheld sequence: keyframes every 2-4 s, each a camera centre near a look-at target.

    The sequence has a focus (mostly the scene's region of interest) whose surroundings it films with
    probability 0.7 per keyframe (else anywhere in the scene), so the sequences of one scene overlap
    partly, as 7-Scenes' sequences do.
    """
    spec = FAMILIES[scene.family]
    pts, w = _interest(scene)
    duration = rng.uniform(*params.duration_s)
    dt = rng.uniform(2.0, 4.0)
    K = max(2, int(math.ceil(duration / dt)) + 1)
    key_t = np.arange(K) * dt
    # most sequences of a scene film its region of interest (7-Scenes: one desk, one kitchen corner)
    focus = scene.focus if rng.random() < 0.5 else pts[int(rng.choice(len(pts), p=w))]
    if scene.family == "tabletop":  # everything revolves around the table
        tops = scene.centre[scene.kind == SURFACE]
        if len(tops):
            focus = tops[int(rng.integers(len(tops)))] + np.array([0, 0, 0.05])
    # people film a scene from its open side: headings around the direction from the focus to the room centre
    to_centre = scene.room[:2] / 2 - focus[:2]
    heading = math.atan2(to_centre[1], to_centre[0]) if np.linalg.norm(to_centre) > 0.3 else rng.uniform(-math.pi, math.pi)
    heading += rng.normal(0.0, 0.5)
    blockers = np.flatnonzero(scene.occluder & (scene.half[:, 2] > 0.2) & np.isin(scene.kind, (OBJECT, FURNITURE, SURFACE)))
    near = np.flatnonzero(np.linalg.norm(pts - focus, axis=1) < 1.2)
    if len(near) == 0:
        near = np.arange(len(pts))
    t_near = pts[rng.choice(near, size=K, p=w[near] / w[near].sum())]
    t_any = pts[rng.choice(len(pts), size=K, p=w)]
    targets = np.where((rng.random(K) < 0.7)[:, None], t_near, t_any) + rng.normal(0, 0.15, (K, 3))
    positions = _camera_positions(scene, rng, spec, targets, focus, heading, blockers)
    heights = rng.uniform(*spec.cam_height, K)
    max_step = 0.5 * dt
    pause = rng.random(K) < params.pause_prob
    for k in range(1, K):  # a person walks: keyframes stay within a couple of metres
        if pause[k]:  # ... or stands and pans: little parallax between such frames
            positions[k] = positions[k - 1] + rng.normal(0.0, 0.04, 3)
            continue
        step = positions[k] - positions[k - 1]
        n = float(np.linalg.norm(step))
        if n > max_step:
            positions[k] = positions[k - 1] + step * (max_step / n)
            positions[k, 2] = float(scene.floor_height(positions[k, :2])) + heights[k]
    roll = rng.normal(0.0, math.radians(5.0), K)
    return Trajectory(key_t, positions, targets, roll, float(key_t[-1]))
