"""The named scenes: one furnished room, an apartment of four rooms joined by doorways, and a deep hall.

Each layout is fixed by its name; the seed only nudges the furniture (see :func:`scene.assemble`).
Camera paths: the room is circled around its table, looking inwards; the apartment loop goes
living room -> kitchen -> study -> bedroom -> living room, straight through each doorway; the hall is
walked near its walls, looking across it (4-7 m), where Kinect-like depth noise nears the truncation.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from .scene import (
    Group,
    Scene,
    assemble,
    box,
    chair,
    cylinder,
    floor_lamp,
    outer_walls,
    picture,
    place,
    round_table,
    shelf,
    shelf_levels,
    slabs,
    sofa,
    sphere,
    switch,
    table,
    trinkets,
    wall,
)
from .texture import Material

HEIGHT = 2.7  # floor to ceiling


def _m(pattern: str, *colors: tuple[float, float, float], scale: float = 0.1, axis: int = 2) -> Material:
    return Material(pattern, colors, scale, axis)


# Palettes: distinct hues and patterns per object so that colour tells surfaces apart.
OAK = _m("tiles", (0.62, 0.45, 0.28), (0.78, 0.6, 0.4), (0.3, 0.22, 0.15), scale=0.3)
SLATE = _m("tiles", (0.35, 0.38, 0.42), (0.55, 0.57, 0.6), (0.85, 0.85, 0.8), scale=0.25)
PARQUET = _m("stripes", (0.55, 0.36, 0.2), (0.68, 0.48, 0.3), (0.47, 0.3, 0.18), scale=0.09, axis=0)
CARPET = _m("waves", (0.3, 0.35, 0.55), (0.5, 0.45, 0.7), scale=0.6)
CEILING = _m("waves", (0.88, 0.88, 0.84), (0.96, 0.95, 0.9), scale=0.9)
PLASTER = [_m("waves", (0.8, 0.75, 0.62), (0.9, 0.86, 0.74), scale=0.7),
           _m("stripes", (0.72, 0.8, 0.75), (0.82, 0.88, 0.82), scale=0.22, axis=0),
           _m("stripes", (0.8, 0.7, 0.72), (0.9, 0.8, 0.8), scale=0.3, axis=1),
           _m("waves", (0.65, 0.72, 0.85), (0.8, 0.85, 0.92), scale=0.5),
           _m("checker", (0.85, 0.82, 0.7), (0.75, 0.72, 0.62), scale=0.4)]
WOOD = _m("rings", (0.55, 0.35, 0.18), (0.75, 0.52, 0.3), scale=0.05, axis=0)
DARK_WOOD = _m("rings", (0.3, 0.18, 0.1), (0.45, 0.3, 0.18), scale=0.04, axis=1)
METAL = _m("stripes", (0.25, 0.25, 0.28), (0.45, 0.45, 0.5), scale=0.02)
FABRIC = _m("checker", (0.6, 0.15, 0.12), (0.75, 0.3, 0.2), scale=0.08)
CUSHION = _m("stripes", (0.85, 0.75, 0.3), (0.6, 0.45, 0.15), scale=0.06, axis=0)
WHITE = _m("waves", (0.85, 0.85, 0.86), (0.95, 0.95, 0.97), scale=0.3)
BLUE = _m("checker", (0.15, 0.3, 0.6), (0.3, 0.5, 0.8), scale=0.15)
GREEN = _m("stripes", (0.2, 0.5, 0.25), (0.45, 0.7, 0.35), scale=0.05)
SCREEN = _m("waves", (0.05, 0.08, 0.12), (0.25, 0.35, 0.5), scale=0.35)
ART = [_m("checker", (0.9, 0.6, 0.1), (0.1, 0.2, 0.5), scale=0.12),
       _m("waves", (0.8, 0.2, 0.3), (0.2, 0.6, 0.7), scale=0.25),
       _m("stripes", (0.1, 0.1, 0.1), (0.9, 0.9, 0.2), (0.8, 0.2, 0.1), scale=0.08, axis=0)]
BRIGHT = [_m("checker", (0.95, 0.2, 0.15), (0.95, 0.85, 0.2), scale=0.015),
          _m("checker", (0.1, 0.6, 0.9), (0.9, 0.95, 0.95), scale=0.012),
          _m("stripes", (0.2, 0.8, 0.3), (0.05, 0.3, 0.1), scale=0.012),
          _m("stripes", (0.9, 0.4, 0.8), (0.3, 0.1, 0.4), scale=0.01),
          _m("waves", (0.95, 0.6, 0.1), (0.4, 0.1, 0.05), scale=0.04),
          _m("checker", (0.1, 0.1, 0.12), (0.85, 0.85, 0.9), scale=0.02)]


def room(rng: np.random.Generator) -> Scene:
    """A 5 x 4 x 2.7 m room: table with small objects, sofa, shelf, crates, lamp, ball, stool."""
    fixed = (slabs(0, 0, 5, 4, HEIGHT, OAK, CEILING) + outer_walls(0, 0, 5, 4, HEIGHT, tuple(PLASTER[:4]))
             + [box(0.02, 2.0, 0, 0.04, 0.9, 2.05, DARK_WOOD),       # door panel on the west wall
                box(2.5, 2.0, 0, 2.4, 1.6, 0.01, CARPET, yaw_deg=12)]  # rug under the table
             + place(switch(WHITE), 0.0, 2.7, 90) + place(switch(METAL), 5.0, 0.6, -90)
             + place(picture(0.9, 0.6, ART[0]), 1.6, 4.0) + place(picture(0.7, 0.5, ART[1]), 3.2, 0.0, 180))
    levels = shelf_levels(1.8, 5)
    fixed += place(shelf(1.4, 0.35, 1.8, 5, DARK_WOOD, PLASTER[4])
                   + place(trinkets(BRIGHT, 1), 0, -0.02, 0, levels[1])
                   + place(trinkets(BRIGHT, 2), 0.1, -0.02, 180, levels[2])
                   + place(trinkets(BRIGHT, 4), -0.2, -0.02, 0, levels[3]), 4.805, 2.0, -90)
    groups = [
        Group(place(table(1.2, 0.8, 0.76, WOOD, METAL) + place(trinkets(BRIGHT, 0), 0, 0, 0, 0.76),
                    2.5, 2.0, 12), shift=0.08, turn=np.radians(8)),
        Group(place(chair(DARK_WOOD, FABRIC), 3.45, 2.1, -80)),
        Group(place(sofa(2.0, FABRIC, CUSHION), 2.0, 0.5, 180), shift=0.04, turn=0.0),
        Group(place([box(0, 0, 0, 0.55, 0.55, 0.55, GREEN), box(0.03, 0.02, 0.55, 0.35, 0.3, 0.3, BLUE, -35)],
                    0.6, 3.35, 25), shift=0.08, turn=np.radians(15)),
        Group(place(floor_lamp(WHITE, METAL), 4.55, 0.45)),
        Group([sphere(1.3, 1.35, 0, 0.15, ART[2])], shift=0.1),
        Group([cylinder(4.3, 3.5, 0, 0.18, 0.45, BLUE)], shift=0.08),
        Group(place(trinkets(BRIGHT, 3), 1.35, 3.45, -20)),
    ]
    angles = np.radians(-90 + 36 * np.arange(10))
    path = np.column_stack([2.5 + 1.6 * np.cos(angles), 2.0 + 1.25 * np.sin(angles)])
    gaze = [75, 60, 95, 50, 80, 100, 55, 85, 65, 90]
    return assemble("room", fixed, groups, path, gaze, rng)


def _door_line(a: tuple[float, float], b: tuple[float, float]) -> list[tuple[float, float]]:
    """Four collinear control points from a to b: the B-spline runs straight through the doorway between."""
    return [(a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1])) for f in (0.0, 0.325, 0.675, 1.0)]


def apartment(rng: np.random.Generator) -> Scene:
    """A 9.5 x 8.5 m flat: living room (SW), kitchen (SE), study (NE), bedroom (NW), four doorways."""
    fixed = (slabs(0, 0, 5.5, 4.5, HEIGHT, OAK, CEILING) + slabs(5.5, 0, 9.5, 4.5, HEIGHT, SLATE, CEILING)
             + slabs(5.5, 4.5, 9.5, 8.5, HEIGHT, PARQUET, CEILING) + slabs(0, 4.5, 5.5, 8.5, HEIGHT, CARPET, CEILING)
             + outer_walls(0, 0, 9.5, 8.5, HEIGHT, tuple(PLASTER[:4]))
             + wall((5.5, 0), (5.5, 4.5), HEIGHT, PLASTER[4], doors=(2.25,))
             + wall((5.5, 4.5), (9.5, 4.5), HEIGHT, PLASTER[1], doors=(7.5,))
             + wall((5.5, 4.5), (5.5, 8.5), HEIGHT, PLASTER[0], doors=(7.2,))
             + wall((0, 4.5), (5.5, 4.5), HEIGHT, PLASTER[3], doors=(2.75,))
             + place(switch(WHITE), 3.5, 4.45) + place(picture(1.0, 0.6, ART[0]), 4.6, 4.45)
             + place(picture(0.9, 0.5, ART[1]), 0.0, 2.2, 90) + place(switch(METAL), 5.55, 3.2, 90)
             + place(switch(WHITE), 8.3, 4.55, 180) + place(picture(0.8, 0.6, ART[2]), 9.5, 6.3, -90)
             + place(switch(METAL), 3.5, 4.55, 180) + place(picture(0.8, 0.5, ART[1]), 0.0, 5.6, 90)
             # Kitchen: counters along the south and east walls, wall cabinets, fridge.
             + [box(7.2, 0.3, 0, 3.0, 0.6, 0.9, WHITE), box(9.2, 1.8, 0, 0.6, 3.4, 0.9, WHITE),
                box(7.2, 0.3, 0.9, 3.0, 0.6, 0.03, SLATE), box(9.2, 1.8, 0.9, 0.6, 3.4, 0.03, SLATE),
                box(9.325, 1.8, 1.5, 0.35, 3.0, 0.7, BLUE), box(9.1, 4.05, 0, 0.7, 0.7, 1.85, WHITE)]
             # Living room: TV bench and screen; bedroom: bed, headboard, wardrobe.
             + [box(3.3, 0.25, 0, 1.6, 0.4, 0.45, DARK_WOOD), box(3.3, 0.12, 0.55, 1.1, 0.05, 0.65, SCREEN),
                box(3.3, 0.12, 0.45, 0.2, 0.08, 0.1, METAL),
                box(0.85, 7.375, 0, 1.6, 2.15, 0.45, WOOD), box(0.85, 7.35, 0.45, 1.5, 2.0, 0.2, CUSHION),
                box(0.85, 8.4, 0, 1.6, 0.1, 1.0, DARK_WOOD), box(4.4, 8.15, 0, 1.6, 0.6, 2.1, PLASTER[2])]
             + place(trinkets(BRIGHT, 5), 7.0, 0.3, 0, 0.93) + place(trinkets(BRIGHT, 2), 9.2, 2.5, 90, 0.93)
             # Shelves, the study desk, the bedroom's dresser and the kitchen's pendant lamp stay put.
             + place(shelf(1.2, 0.35, 1.8, 5, DARK_WOOD, PLASTER[1])
                     + place(trinkets(BRIGHT, 1), 0, -0.02, 0, shelf_levels(1.8, 5)[2]), 5.255, 0.95, -90)
             + [sphere(7.55, 2.45, 1.95, 0.15, WHITE), cylinder(7.55, 2.45, 2.25, 0.008, 0.45, METAL)]
             + place(table(1.4, 0.7, 0.75, DARK_WOOD, METAL) + place(trinkets(BRIGHT, 4), 0, 0.1, 0, 0.75),
                     9.1, 6.3, -90)
             + place(shelf(1.6, 0.3, 2.0, 6, WOOD, PLASTER[3])
                     + place(trinkets(BRIGHT, 2), 0, -0.02, 0, shelf_levels(2.0, 6)[3]), 6.9, 8.33)
             + [box(1.0, 4.8, 0, 1.2, 0.5, 0.8, WHITE)] + place(trinkets(BRIGHT, 4), 1.0, 4.8, 180, 0.8))
    groups = [
        # Living room.
        Group(place(sofa(2.0, FABRIC, CUSHION), 0.5, 2.2, 90), shift=0.04, turn=0.0),
        Group(place(table(1.0, 0.55, 0.42, WOOD, METAL) + place(trinkets(BRIGHT, 0), 0, 0, 90, 0.42),
                    1.55, 2.2, 90)),
        Group(place(floor_lamp(WHITE, METAL), 0.45, 4.05)),
        Group([sphere(4.2, 3.6, 0, 0.12, ART[2])], shift=0.1),
        # Kitchen.
        Group(place(round_table(0.4, 0.74, WOOD, METAL) + place(trinkets(BRIGHT, 3), 0, 0, 0, 0.74), 7.55, 2.45)),
        # Study.
        Group(place(chair(METAL, BLUE), 8.55, 6.3, 90), shift=0.03),
        Group([cylinder(6.2, 5.2, 0, 0.03, 0.9, METAL), sphere(6.2, 5.2, 0.9, 0.18, ART[1])], shift=0.08),
        Group([box(8.95, 5.0, 0, 0.6, 0.6, 0.5, GREEN)], shift=0.05, turn=np.radians(5)),
        # Bedroom.
        Group(place([box(0, 0, 0, 0.45, 0.4, 0.5, WOOD)] + place(trinkets(BRIGHT, 5), 0, 0, 0, 0.5), 2.0, 8.2),
              shift=0.03),
        Group([box(2.8, 6.3, 0, 1.8, 1.2, 0.01, FABRIC)], shift=0.1),
        Group([sphere(3.6, 5.3, 0, 0.1, BLUE)], shift=0.1),
    ]
    path = ([(2.45, 2.5), (2.8, 1.35), (3.9, 1.35)] + _door_line((4.5, 2.25), (6.5, 2.25))
            + [(7.4, 1.45), (8.45, 1.85), (8.35, 3.0)] + _door_line((7.5, 3.5), (7.5, 5.5))
            + [(7.95, 6.4), (7.6, 7.35)] + _door_line((6.5, 7.2), (4.5, 7.2))
            + [(3.4, 7.3), (2.4, 6.8), (2.6, 6.0)] + _door_line((2.75, 5.5), (2.75, 3.5)))
    # The loop turns left around the central walls: furniture stands outside it, to the right.
    gaze = ([-60, -50, -30] + [0] * 4 + [-50, -60, -40] + [0] * 4 + [-60, -45] + [0] * 4 + [-40, -70, -50]
            + [0] * 4)
    return assemble("apartment", fixed, groups, np.array(path), gaze, rng)


def hall(rng: np.random.Generator) -> Scene:
    """A deep 11 x 7 m hall: the camera walks near the walls looking across it (median depth above 3 m)."""
    fixed = (slabs(0, 0, 11, 7, HEIGHT, PARQUET, CEILING) + outer_walls(0, 0, 11, 7, HEIGHT, tuple(PLASTER[:4]))
             + place(picture(1.2, 0.8, ART[0]), 3.0, 7.0) + place(picture(1.0, 0.6, ART[1]), 8.0, 7.0)
             + place(picture(0.9, 0.7, ART[2]), 5.5, 0.0, 180) + place(picture(1.0, 0.6, ART[0]), 11.0, 3.5, -90)
             + place(picture(0.8, 0.6, ART[1]), 0.0, 4.0, 90) + place(switch(WHITE), 0.0, 1.2, 90)
             + place(shelf(1.6, 0.35, 2.0, 6, DARK_WOOD, PLASTER[4])
                     + place(trinkets(BRIGHT, 1), 0, -0.02, 0, shelf_levels(2.0, 6)[2]), 6.5, 6.805)
             + place(shelf(1.4, 0.35, 1.8, 5, WOOD, PLASTER[1])
                     + place(trinkets(BRIGHT, 2), 0, -0.02, 0, shelf_levels(1.8, 5)[3]), 10.805, 5.2, -90)
             + [box(2.0, 0.3, 0, 2.2, 0.5, 0.9, WHITE), box(0.3, 5.6, 0, 0.5, 1.6, 1.1, DARK_WOOD)]
             # Pillars down the middle and cabinets along the walls: structure at every depth.
             + [cylinder(x, 3.5, 0, 0.22, HEIGHT, PLASTER[4]) for x in (2.8, 8.2)]
             + [box(4.2, 6.75, 0, 1.0, 0.5, 1.4, BLUE), box(8.6, 0.25, 0, 1.2, 0.5, 1.2, DARK_WOOD),
                box(10.75, 2.0, 0, 0.5, 1.0, 0.8, GREEN), box(0.25, 2.6, 0, 0.5, 0.9, 1.6, WOOD)])
    groups = [
        Group(place(table(1.8, 0.9, 0.76, WOOD, METAL) + place(trinkets(BRIGHT, 0), 0, 0, 0, 0.76),
                    5.5, 3.5, 8), shift=0.1, turn=np.radians(8)),
        Group(place(chair(DARK_WOOD, FABRIC), 5.5, 4.25, 180)),
        Group(place(sofa(2.2, FABRIC, CUSHION), 8.6, 6.3, 0), shift=0.05, turn=0.0),
        Group(place([box(0, 0, 0, 0.6, 0.6, 0.6, GREEN), box(0.03, 0.02, 0.6, 0.4, 0.3, 0.3, BLUE, -30)],
                    9.8, 0.8, 20), shift=0.08, turn=np.radians(15)),
        Group(place(floor_lamp(WHITE, METAL), 0.5, 0.5)),
        Group([sphere(3.2, 4.9, 0, 0.2, ART[2])], shift=0.1),
        Group([cylinder(7.8, 2.6, 0, 0.25, 1.0, BLUE)], shift=0.08),
        Group(place(round_table(0.45, 0.74, WOOD, METAL) + place(trinkets(BRIGHT, 3), 0, 0, 0, 0.74), 2.6, 2.6)),
    ]
    path = [(1.4, 1.4), (4.0, 1.2), (7.0, 1.2), (9.6, 1.4), (9.8, 3.5), (9.6, 5.6), (7.0, 5.8), (4.0, 5.8),
            (1.4, 5.6), (1.2, 3.5)]
    gaze = [70, 85, 90, 75, 85, 70, 85, 90, 75, 85]
    return assemble("hall", fixed, groups, np.array(path), gaze, rng)


SCENES: dict[str, Callable[[np.random.Generator], Scene]] = {"room": room, "apartment": apartment, "hall": hall}
