"""Terrain classes of the mixed-terrain testbed and their contact properties.

The classes follow the paper's testbed (Sec. VI-A): deformable sand and stone dust, rigid rocks
and boulders, concrete and grass; mud is added for Verti-Bench worlds. The numbers are the ground
truth of the simulated world only (the planner never reads them): sliding friction ``mu`` is a
Coulomb coefficient for a rubber tyre on that surface, rolling resistance ``crr`` is a
dimensionless coefficient (resisting force = crr * normal force). Sources: tyre-terrain tables
for small rovers (Wong, *Theory of Ground Vehicles*, 4th ed., Table 2.1/2.4: concrete
mu 0.8-0.9, crr 0.01-0.02; grass/firm soil crr 0.05-0.1; loose sand mu 0.3-0.5, crr 0.15-0.3),
scaled to a 1/10 crawler tyre.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class TerrainClass:
    """One terrain class.

    Attributes:
        index: label value stored in course label grids.
        name: class name.
        mu: sliding friction coefficient [-].
        crr: rolling-resistance coefficient [-].
        deformable: whether the surface deforms (sand, stone dust, mud).
        color_bgr: display colour (B, G, R) for plots and simple textures.
    """

    index: int
    name: str
    mu: float
    crr: float
    deformable: bool
    color_bgr: tuple[int, int, int]


CLASSES: tuple[TerrainClass, ...] = (
    TerrainClass(0, "concrete", 0.90, 0.015, False, (170, 170, 170)),
    TerrainClass(1, "grass", 0.70, 0.060, False, (60, 150, 60)),
    TerrainClass(2, "stone_dust", 0.60, 0.080, True, (120, 160, 190)),
    TerrainClass(3, "sand", 0.45, 0.250, True, (120, 200, 230)),
    TerrainClass(4, "rock", 0.85, 0.020, False, (90, 90, 110)),
    TerrainClass(5, "mud", 0.35, 0.300, True, (40, 70, 100)),
)
NUM_CLASSES = len(CLASSES)
BY_NAME = {c.name: c for c in CLASSES}

CONCRETE, GRASS, STONE_DUST, SAND, ROCK, MUD = (c.index for c in CLASSES)


def class_by_name(name: str) -> TerrainClass:
    """Look up a class by name, with a clear error for an unknown one."""
    try:
        return BY_NAME[name]
    except KeyError:
        raise ValueError(f"unknown terrain class {name!r}; known: {sorted(BY_NAME)}") from None
