"""Scene type and the building blocks of the procedural layouts (walls with doorways, furniture).

World frame: z up, the floor at z = 0, metres; room interiors start at x = y = 0. Furniture is made in
its own frame (origin on the floor at its centre, front towards local -y) and placed with a yaw.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .primitives import Box, Cylinder, Primitive, Sphere
from .texture import Material
from .trajectory import EYE_HEIGHTS, bspline_loop

WALL = 0.1          # wall and slab thickness
DOOR = (1.0, 2.05)  # doorway width and height
# Furniture the seed moves must keep this far from the nominal camera path (handheld jitter is ~2 cm).
PATH_MARGIN = 0.45


@dataclass(frozen=True, eq=False)
class Scene:
    """Primitives plus the camera path's control polygon.

    Attributes:
        name: the scene name.
        primitives: every surface of the scene.
        path: [K, 2] closed control polygon (x, y) of the camera path, a uniform cubic B-spline.
        gaze: [K] yaw of the view relative to the direction of travel at each control point (radians).
    """

    name: str
    primitives: tuple[Primitive, ...]
    path: np.ndarray
    gaze: np.ndarray
    corners: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "corners", np.stack([p.corners() for p in self.primitives]))

    def sdf(self, points: np.ndarray) -> np.ndarray:
        """Distance [N] of world points [N, 3] to the nearest primitive (negative inside one)."""
        return np.min([p.sdf(points) for p in self.primitives], axis=0)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """World axis-aligned bounds (min [3], max [3]) of all primitives."""
        flat = self.corners.reshape(-1, 3)
        return flat.min(axis=0), flat.max(axis=0)


@dataclass(frozen=True, eq=False)
class Group:
    """Primitives that the seed moves together: up to ``shift`` metres and ``turn`` radians."""

    prims: list[Primitive]
    shift: float = 0.05
    turn: float = math.radians(6)


def assemble(name: str, fixed: list[Primitive], groups: list[Group], path: np.ndarray,
             gaze_deg: list[float], rng: np.random.Generator) -> Scene:
    """Build a scene, jittering each group by the seed unless that brings it near the camera path."""
    path = np.asarray(path, dtype=np.float64)
    dense, _ = bspline_loop(path, 50)
    probe = np.concatenate([np.column_stack([dense, np.full(len(dense), z)]) for z in EYE_HEIGHTS])
    prims = list(fixed)
    for g in groups:
        # Draw for every group whatever happens, so one rejection does not reshuffle the others.
        turn = rng.uniform(-1.0, 1.0) * g.turn
        shift = np.append(rng.uniform(-1.0, 1.0, 2) * g.shift, 0.0)
        pivot = np.mean([p.center for p in g.prims], axis=0)
        moved = [p.moved(turn, pivot, shift) for p in g.prims]
        clear = min(p.sdf(probe).min() for p in moved) >= PATH_MARGIN
        prims += moved if clear else g.prims
    return Scene(name, tuple(prims), path, np.radians(gaze_deg))


def place(parts: list[Primitive], x: float, y: float, yaw_deg: float = 0.0, z: float = 0.0) -> list[Primitive]:
    """Parts built around the origin, turned by ``yaw_deg`` and moved to (x, y, z)."""
    return [p.moved(math.radians(yaw_deg), np.zeros(3), np.array([x, y, z])) for p in parts]


def box(cx: float, cy: float, z0: float, sx: float, sy: float, sz: float, mat: Material,
        yaw_deg: float = 0.0) -> Box:
    """A box of size (sx, sy, sz) standing on z0, centred at (cx, cy)."""
    return Box(center=(cx, cy, z0 + sz / 2), material=mat, yaw=math.radians(yaw_deg),
               half=np.array([sx, sy, sz]) / 2)


def cylinder(cx: float, cy: float, z0: float, radius: float, height: float, mat: Material) -> Cylinder:
    """A vertical cylinder standing on z0."""
    return Cylinder(center=(cx, cy, z0 + height / 2), material=mat, radius=radius, half_height=height / 2)


def sphere(cx: float, cy: float, z0: float, radius: float, mat: Material) -> Sphere:
    """A sphere resting on z0."""
    return Sphere(center=(cx, cy, z0 + radius), material=mat, radius=radius)


def slabs(x0: float, y0: float, x1: float, y1: float, height: float, floor: Material,
          ceiling: Material) -> list[Primitive]:
    """Floor (top at z = 0) and ceiling (bottom at ``height``) of a rectangular interior."""
    sx, sy = x1 - x0 + 2 * WALL, y1 - y0 + 2 * WALL
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    return [box(cx, cy, -WALL, sx, sy, WALL, floor), box(cx, cy, height, sx, sy, WALL, ceiling)]


def wall(a: tuple[float, float], b: tuple[float, float], height: float, mat: Material,
         doors: tuple[float, ...] = ()) -> list[Primitive]:
    """An axis-aligned wall of thickness WALL centred on the segment a-b, with doorways.

    Args:
        doors: positions of doorway centres along the wall, in the varying world coordinate.
    """
    along = 0 if a[1] == b[1] else 1
    lo, hi = sorted((a[along], b[along]))
    fixed = a[1 - along]
    width, door_h = DOOR
    cuts = [lo] + [c for d in sorted(doors) for c in (d - width / 2, d + width / 2)] + [hi]
    out = []

    def piece(s0: float, s1: float, z0: float, z1: float) -> None:
        c = ((s0 + s1) / 2, fixed) if along == 0 else (fixed, (s0 + s1) / 2)
        size = (s1 - s0, WALL) if along == 0 else (WALL, s1 - s0)
        out.append(box(c[0], c[1], z0, size[0], size[1], z1 - z0, mat))

    for s0, s1 in zip(cuts[0::2], cuts[1::2]):
        piece(s0, s1, 0.0, height)
    for s0, s1 in zip(cuts[1:-1:2], cuts[2:-1:2]):
        piece(s0, s1, door_h, height)  # lintel
    return out


def outer_walls(x0: float, y0: float, x1: float, y1: float, height: float,
                mats: tuple[Material, Material, Material, Material]) -> list[Primitive]:
    """Four closed walls (south, north, west, east materials) around an interior; the x-walls run
    over the corners."""
    h = WALL / 2
    return (wall((x0 - WALL, y0 - h), (x1 + WALL, y0 - h), height, mats[0])
            + wall((x0 - WALL, y1 + h), (x1 + WALL, y1 + h), height, mats[1])
            + wall((x0 - h, y0), (x0 - h, y1), height, mats[2])
            + wall((x1 + h, y0), (x1 + h, y1), height, mats[3]))


# Furniture, in its own frame (front towards -y) ---------------------------------------------------

def table(width: float, depth: float, height: float, top: Material, legs: Material) -> list[Primitive]:
    """A table: a 4 cm top on four round legs."""
    out: list[Primitive] = [box(0, 0, height - 0.04, width, depth, 0.04, top)]
    for sx in (-1, 1):
        for sy in (-1, 1):
            out.append(cylinder(sx * (width / 2 - 0.07), sy * (depth / 2 - 0.07), 0, 0.025, height - 0.04, legs))
    return out


def round_table(radius: float, height: float, top: Material, foot: Material) -> list[Primitive]:
    """A pedestal table: round top, central column, round foot."""
    return [cylinder(0, 0, height - 0.035, radius, 0.035, top), cylinder(0, 0, 0.03, 0.04, height - 0.065, foot),
            cylinder(0, 0, 0, 0.22, 0.03, foot)]


def shelf(width: float, depth: float, height: float, boards: int, mat: Material, back: Material) -> list[Primitive]:
    """An open shelf unit: two sides, a back panel at +y, ``boards`` boards including top and bottom."""
    t = 0.025
    out: list[Primitive] = [box(sx * (width - t) / 2, 0, 0, t, depth, height, mat) for sx in (-1, 1)]
    out.append(box(0, (depth - t) / 2, 0, width - 2 * t, t, height, back))
    for k in range(boards):
        z = k * (height - t) / (boards - 1)
        out.append(box(0, -t / 2, z, width - 2 * t, depth - t, t, mat))
    return out


def shelf_levels(height: float, boards: int) -> list[float]:
    """Heights of the upper faces of a :func:`shelf`'s boards."""
    t = 0.025
    return [k * (height - t) / (boards - 1) + t for k in range(boards)]


def sofa(width: float, cover: Material, cushion: Material) -> list[Primitive]:
    """A sofa-like block: base, back rest at +y, two arms, two seat cushions."""
    d = 0.9
    out = [box(0, 0.05, 0, width - 0.4, d - 0.1, 0.3, cover),
           box(0, d / 2 - 0.1, 0, width, 0.2, 0.85, cover)]
    out += [box(sx * (width / 2 - 0.1), 0, 0, 0.2, d, 0.6, cover) for sx in (-1, 1)]
    out += [box(sx * (width - 0.4) / 4, -0.05, 0.3, (width - 0.44) / 2, d - 0.3, 0.14, cushion) for sx in (-1, 1)]
    return out


def chair(mat: Material, seat: Material) -> list[Primitive]:
    """A chair: four legs, seat, back rest at +y."""
    out: list[Primitive] = [box(sx * 0.19, sy * 0.19, 0, 0.035, 0.035, 0.43, mat) for sx in (-1, 1) for sy in (-1, 1)]
    return out + [box(0, 0, 0.43, 0.44, 0.44, 0.04, seat), box(0, 0.2, 0.47, 0.44, 0.04, 0.42, mat)]


def floor_lamp(shade: Material, pole: Material) -> list[Primitive]:
    """A lamp: round foot, thin pole, spherical shade."""
    return [cylinder(0, 0, 0, 0.16, 0.03, pole), cylinder(0, 0, 0.03, 0.015, 1.45, pole),
            sphere(0, 0, 1.45, 0.17, shade)]


def trinkets(palette: list[Material], kind: int = 0) -> list[Primitive]:
    """Small objects (all sizes 1-8 cm) spread over about 40 x 25 cm, standing on z = 0.

    They are what a 10-25 cm coarse grid misses: cubes, spheres, a thin rod, a cup, a small book.
    """
    m = [palette[(kind + i) % len(palette)] for i in range(6)]
    return [
        box(-0.15, -0.06, 0, 0.05, 0.05, 0.05, m[0], yaw_deg=20 + 25 * kind),
        box(-0.03, 0.07, 0, 0.035, 0.035, 0.035, m[1], yaw_deg=-35),
        sphere(0.07, -0.05, 0, 0.025, m[2]),
        cylinder(0.16, 0.06, 0, 0.006, 0.075, m[3]),
        cylinder(0.02, -0.08, 0, 0.032, 0.07, m[4]),
        box(-0.14, 0.08, 0, 0.07, 0.05, 0.02, m[5], yaw_deg=10),
    ]


def switch(mat: Material) -> list[Primitive]:
    """A light switch (7 x 2 x 7 cm, a small object), flat on a wall at +y, 1.1 m up."""
    return [box(0, -0.01, 1.1, 0.07, 0.02, 0.07, mat)]


def picture(width: float, height: float, mat: Material) -> list[Primitive]:
    """A framed picture 3 cm thick, flat on a wall at +y, centred 1.45 m up."""
    return [box(0, -0.015, 1.45 - height / 2, width, 0.03, height, mat)]
