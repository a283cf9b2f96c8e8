"""Furniture built from primitives (boxes and cylinders) for the synthetic scenes.

An object model is a list of :class:`Part` in the object's own frame: x along its width, y along
its depth (+y is its back, the side that goes against a wall), z up from its bottom at z = 0,
centred on its footprint. Each part is a prism (a box, or a cylinder with ``sides`` faces) with a
colour role (0 the main colour, 1 the secondary: legs, handles, frames).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np


@dataclass(frozen=True)
class Part:
    """A prism: ``centre`` and ``size`` float64 (3,) in the object frame; a box or a cylinder."""

    centre: tuple[float, float, float]
    size: tuple[float, float, float]
    cylinder: bool = False
    role: int = 0


_BOX_FACES = np.array([[0, 2, 1], [0, 3, 2], [4, 5, 6], [4, 6, 7], [0, 1, 5], [0, 5, 4],
                       [1, 2, 6], [1, 6, 5], [2, 3, 7], [2, 7, 6], [3, 0, 4], [3, 4, 7]], dtype=np.int32)


def _ring(sides: int) -> np.ndarray:
    a = np.arange(sides) * (2.0 * math.pi / sides)
    return np.stack([np.cos(a), np.sin(a)], axis=1) * 0.5


def _prism_faces(sides: int) -> np.ndarray:
    """Triangles of a prism whose vertices are ``sides`` bottom then ``sides`` top (outward)."""
    i = np.arange(sides)
    j = (i + 1) % sides
    side = np.concatenate([np.stack([i, j, j + sides], 1), np.stack([i, j + sides, i + sides], 1)])
    fan = np.arange(1, sides - 1)
    bottom = np.stack([np.zeros_like(fan), fan + 1, fan], 1)
    top = np.stack([np.full_like(fan, sides), fan + sides, fan + 1 + sides], 1)
    return np.concatenate([side, bottom, top]).astype(np.int32)


_CYL_SIDES = 10
_CYL_FACES = _prism_faces(_CYL_SIDES)
_CYL_RING = _ring(_CYL_SIDES)
_SQUARE = np.array([[-0.5, -0.5], [0.5, -0.5], [0.5, 0.5], [-0.5, 0.5]])


def part_mesh(part: Part) -> tuple[np.ndarray, np.ndarray]:
    """(vertices float64 (V, 3), faces int32 (F, 3)) of one part in the object frame."""
    ring = _CYL_RING if part.cylinder else _SQUARE
    faces = _CYL_FACES if part.cylinder else _BOX_FACES
    cx, cy, cz = part.centre
    sx, sy, sz = part.size
    xy = ring * (sx, sy) + (cx, cy)
    n = len(ring)
    verts = np.empty((2 * n, 3))
    verts[:n, :2] = xy
    verts[n:, :2] = xy
    verts[:n, 2] = cz - sz / 2.0
    verts[n:, 2] = cz + sz / 2.0
    return verts, faces


def model_mesh(parts: list[Part]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(vertices (V, 3) float64, faces (F, 3) int32, face roles (F,) int8) of a whole model."""
    verts, faces, roles, offset = [], [], [], 0
    for p in parts:
        v, f = part_mesh(p)
        verts.append(v)
        faces.append(f + offset)
        roles.append(np.full(len(f), p.role, dtype=np.int8))
        offset += len(v)
    return np.concatenate(verts), np.concatenate(faces), np.concatenate(roles)


# -- the catalogue ------------------------------------------------------------------------------------
# Each builder maps (w, d, h) to parts. Sizes are sampled from the ranges in CATALOGUE.

def _legs(w, d, h, t=0.05, inset=0.03):
    x, y = w / 2 - inset - t / 2, d / 2 - inset - t / 2
    return [Part((sx * x, sy * y, h / 2), (t, t, h), role=1) for sx in (-1, 1) for sy in (-1, 1)]


def table(w, d, h):
    return [Part((0, 0, h - 0.02), (w, d, 0.04))] + _legs(w, d, h - 0.04)


def chair(w, d, h):
    seat = 0.45
    return ([Part((0, 0, seat - 0.02), (w, d, 0.05)), Part((0, d / 2 - 0.03, (seat + h) / 2), (w, 0.05, h - seat))]
            + _legs(w, d, seat - 0.04, t=0.04))


def stool(w, d, h):
    return [Part((0, 0, h - 0.03), (w, d, 0.06), cylinder=True)] + _legs(w * 0.8, d * 0.8, h - 0.06, t=0.03)


def bed(w, d, h):
    return [Part((0, 0, 0.15), (w, d, 0.3), role=1), Part((0, -0.04, 0.4), (w - 0.04, d - 0.1, 0.2)),
            Part((0, d / 2 - 0.04, h / 2), (w, 0.08, h), role=1)]


def sofa(w, d, h):
    return [Part((0, 0, 0.21), (w, d, 0.42)), Part((0, d / 2 - 0.1, h / 2), (w, 0.2, h)),
            Part((-w / 2 + 0.09, 0, 0.3), (0.18, d, 0.6)), Part((w / 2 - 0.09, 0, 0.3), (0.18, d, 0.6))]


def shelf(w, d, h):
    n = max(2, int(h / 0.38))
    boards = [Part((0, 0, 0.02 + i * (h - 0.04) / n), (w - 0.04, d, 0.03)) for i in range(n + 1)]
    return boards + [Part((-w / 2 + 0.01, 0, h / 2), (0.02, d, h), role=1), Part((w / 2 - 0.01, 0, h / 2), (0.02, d, h), role=1),
                     Part((0, d / 2 - 0.01, h / 2), (w, 0.02, h), role=1)]


def cabinet(w, d, h):
    return [Part((0, 0, h / 2), (w, d, h)), Part((-0.08, -d / 2 - 0.01, h * 0.75), (0.1, 0.02, 0.02), role=1),
            Part((0.08, -d / 2 - 0.01, h * 0.75), (0.1, 0.02, 0.02), role=1)]


def desk(w, d, h):
    return [Part((0, 0, h - 0.02), (w, d, 0.04)), Part((-w / 2 + 0.02, 0, (h - 0.04) / 2), (0.04, d, h - 0.04), role=1),
            Part((w / 2 - 0.02, 0, (h - 0.04) / 2), (0.04, d, h - 0.04), role=1),
            Part((w / 2 - 0.25, 0, h - 0.15), (0.4, d - 0.05, 0.18))]


def lamp(w, d, h):
    shade = min(0.3, h * 0.35)
    return [Part((0, 0, 0.015), (w * 0.6, d * 0.6, 0.03), cylinder=True, role=1),
            Part((0, 0, (h - shade) / 2), (0.025, 0.025, h - shade), role=1),
            Part((0, 0, h - shade / 2), (w, d, shade), cylinder=True)]


def monitor(w, d, h):
    return [Part((0, 0, 0.01), (0.2, 0.15, 0.02), role=1), Part((0, 0.03, 0.08), (0.04, 0.03, 0.14), role=1),
            Part((0, 0, 0.15 + (h - 0.15) / 2), (w, d, h - 0.15))]


def block(w, d, h):
    return [Part((0, 0, h / 2), (w, d, h))]


def cylinder(w, d, h):
    return [Part((0, 0, h / 2), (w, d, h), cylinder=True)]


def plant(w, d, h):
    pot = min(0.35, h * 0.35)
    return [Part((0, 0, pot / 2), (w * 0.6, d * 0.6, pot), cylinder=True, role=1),
            Part((0, 0, pot + (h - pot) / 2), (w, d, h - pot), cylinder=True)]


def armchair(w, d, h):
    return sofa(w, d, h)


@dataclass(frozen=True)
class Kind:
    """A class of object: its builder, size ranges (m), materials, colours (RGB) and affordance."""

    build: Callable[[float, float, float], list[Part]]
    size_lo: tuple[float, float, float]
    size_hi: tuple[float, float, float]
    materials: tuple[str, ...]
    colours: tuple[tuple[int, int, int], ...]
    affordance: str = ""


WOOD = ((120, 80, 45), (150, 105, 60), (95, 60, 35), (180, 140, 95), (70, 45, 30))
FABRIC = ((60, 70, 110), (130, 130, 130), (150, 40, 40), (200, 190, 170), (60, 100, 70), (40, 40, 45))
METAL = ((170, 170, 175), (40, 40, 40), (220, 220, 220))
BRIGHT = ((220, 190, 60), (200, 60, 50), (60, 120, 200), (240, 240, 240), (90, 160, 90), (230, 130, 50))

CATALOGUE: dict[str, Kind] = {
    "table": Kind(table, (0.9, 0.7, 0.7), (1.8, 1.0, 0.78), ("wooden", "glass", "metal"), WOOD, "eating or working"),
    "coffee table": Kind(table, (0.8, 0.5, 0.35), (1.3, 0.8, 0.5), ("wooden", "glass"), WOOD, "putting drinks on"),
    "chair": Kind(chair, (0.42, 0.42, 0.8), (0.52, 0.52, 1.0), ("wooden", "plastic", "metal"), WOOD + METAL, "sitting"),
    "stool": Kind(stool, (0.32, 0.32, 0.45), (0.4, 0.4, 0.75), ("wooden", "metal"), WOOD + METAL, "sitting"),
    "armchair": Kind(armchair, (0.75, 0.75, 0.8), (0.95, 0.9, 1.0), ("fabric", "leather"), FABRIC, "sitting"),
    "bed": Kind(bed, (1.0, 1.9, 0.9), (1.8, 2.1, 1.2), ("wooden",), WOOD, "sleeping"),
    "sofa": Kind(sofa, (1.6, 0.8, 0.75), (2.4, 1.0, 0.95), ("fabric", "leather"), FABRIC, "sitting"),
    "bookshelf": Kind(shelf, (0.6, 0.3, 1.2), (1.2, 0.4, 2.0), ("wooden",), WOOD, "storing books"),
    "cabinet": Kind(cabinet, (0.5, 0.4, 0.7), (1.2, 0.6, 1.1), ("wooden", "metal"), WOOD + METAL, "storage"),
    "wardrobe": Kind(cabinet, (0.9, 0.55, 1.8), (1.6, 0.65, 2.2), ("wooden",), WOOD, "storing clothes"),
    "nightstand": Kind(cabinet, (0.4, 0.35, 0.45), (0.55, 0.45, 0.65), ("wooden",), WOOD, "storage"),
    "desk": Kind(desk, (1.0, 0.55, 0.72), (1.6, 0.8, 0.78), ("wooden", "metal"), WOOD + METAL, "working"),
    "tv stand": Kind(cabinet, (1.0, 0.4, 0.4), (1.8, 0.5, 0.6), ("wooden",), WOOD, "holding a tv"),
    "lamp": Kind(lamp, (0.2, 0.2, 0.35), (0.35, 0.35, 0.6), ("metal", "ceramic"), BRIGHT + METAL, "giving light"),
    "floor lamp": Kind(lamp, (0.3, 0.3, 1.4), (0.45, 0.45, 1.8), ("metal",), BRIGHT + METAL, "giving light"),
    "monitor": Kind(monitor, (0.45, 0.04, 0.4), (0.7, 0.06, 0.55), ("plastic",), ((30, 30, 30), (40, 40, 45), (200, 200, 200)), "showing a screen"),
    "tv": Kind(monitor, (0.9, 0.06, 0.6), (1.4, 0.08, 0.9), ("plastic",), ((20, 20, 20), (35, 35, 40)), "watching"),
    "pillow": Kind(block, (0.4, 0.3, 0.12), (0.6, 0.45, 0.2), ("fabric",), FABRIC + BRIGHT, "resting your head"),
    "book": Kind(block, (0.15, 0.2, 0.03), (0.25, 0.3, 0.06), ("paper",), BRIGHT + FABRIC, "reading"),
    "box": Kind(block, (0.25, 0.25, 0.15), (0.5, 0.45, 0.4), ("cardboard", "plastic"), ((180, 140, 90), (200, 170, 120), (240, 240, 240)), "storage"),
    "cup": Kind(cylinder, (0.07, 0.07, 0.09), (0.1, 0.1, 0.12), ("ceramic",), BRIGHT, "drinking"),
    "trash can": Kind(cylinder, (0.25, 0.25, 0.3), (0.4, 0.4, 0.6), ("plastic", "metal"), METAL + BRIGHT, "throwing things away"),
    "plant": Kind(plant, (0.3, 0.3, 0.5), (0.6, 0.6, 1.4), ("ceramic",), ((50, 120, 50), (70, 140, 60)), "decoration"),
    "basket": Kind(cylinder, (0.35, 0.35, 0.3), (0.5, 0.5, 0.5), ("wicker", "plastic"), ((180, 150, 100), (240, 240, 240)), "laundry"),
    "picture": Kind(block, (0.4, 0.03, 0.3), (1.0, 0.04, 0.8), ("framed",), BRIGHT + WOOD, "decoration"),
    "window": Kind(block, (0.8, 0.08, 0.8), (1.6, 0.1, 1.4), ("glass",), ((200, 210, 220), (230, 235, 240)), "letting light in"),
    "door": Kind(block, (0.8, 0.06, 2.0), (0.95, 0.08, 2.1), ("wooden",), WOOD + ((240, 240, 240),), "entering the room"),
}
