"""Seeded synthetic fragments for the durability, replica and load checks (no data files).

A fragment is a few objects of a seeded room (points in a box, colour, caption, referrals,
box) in a random yaw frame; fragments of one room overlap on the objects they share, so
matching and overlap scoring have real work to do. Deterministic in ``seed``: the same key
always carries the same content, so a retried upload is idempotent.
"""

from __future__ import annotations

import numpy as np

from sgalign_client.fragment import Box, Edge, Fragment, Node
from sgalign_client.geometry import transform_fragment, yaw_transform

_LABELS = ("chair", "table", "sofa", "lamp", "bed", "desk", "shelf", "plant", "cabinet", "monitor")
_COLOURS = ("red", "green", "blue", "white", "black", "brown")


def room_nodes(room_seed: int, n: int = 24, points: int = 32) -> list[Node]:
    """The objects of one seeded room, in the room frame (ids "o0", "o1", ...)."""
    rng = np.random.default_rng(room_seed)
    nodes = []
    for i in range(n):
        label, colour = _LABELS[int(rng.integers(len(_LABELS)))], _COLOURS[int(rng.integers(len(_COLOURS)))]
        size = rng.uniform(0.2, 1.6, 3)
        centre = np.array([*rng.uniform(0, 8, 2), size[2] / 2])
        pts = (centre + (rng.random((points, 3)) - 0.5) * size).astype(np.float32)
        nodes.append(Node(id=f"o{i}", points=pts, caption=f"a {colour} {label} number {i}",
                          referrals=(f"the {colour} {label} {i} stands in room {room_seed}",),
                          box=Box(center=centre, size=size), label=label))
    return nodes


def synthetic_fragment(seed: int, *, map_id: str, session: str, key: str = "", rooms: int = 4,
                       nodes: int = 8) -> Fragment:
    """``nodes`` consecutive objects of room ``seed % rooms`` in a frame drawn from ``seed``."""
    rng = np.random.default_rng(10_000 + seed)
    room_seed = seed % rooms
    objects = room_nodes(room_seed)
    start = int(rng.integers(0, len(objects) - nodes + 1))
    picked = tuple(objects[start + k].replace(id=f"n{k}") for k in range(nodes))
    edges = tuple(Edge(f"n{k}", f"n{k + 1}", "next to") for k in range(nodes - 1))
    fragment = Fragment(nodes=picked, edges=edges, map_id=map_id, session=session, key=key, frame=f"{session}/odom")
    T = yaw_transform(float(rng.uniform(-np.pi, np.pi)), [*rng.uniform(-2, 2, 2), 0.0])
    return transform_fragment(T, fragment)
