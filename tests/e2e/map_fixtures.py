"""End-to-end helpers: synthetic rooms cut into overlapping fragments, and real servers on port 0.

A room is a seeded set of objects (box, points sampled in the box, colour, caption, referrals,
label). A fragment is a subset of a room's objects seen in its own random frame (yaw + shift),
so two fragments of one room overlap exactly on the objects they share.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Sequence

import numpy as np

from sgalign_client.client import MapClient
from sgalign_client.fragment import Box, Edge, Fragment, Node
from sgalign_client.geometry import transform_fragment, yaw_transform

LABELS = ("chair", "table", "sofa", "lamp", "bed", "desk", "shelf", "plant", "cabinet", "monitor",
          "door", "window", "rug", "stool", "bin", "box", "tv", "sink", "toilet", "mirror")
COLOURS = {"red": (200, 40, 40), "green": (40, 160, 60), "blue": (40, 60, 200), "white": (230, 230, 230),
           "black": (25, 25, 25), "brown": (120, 80, 40), "yellow": (220, 200, 50), "grey": (128, 128, 128)}
MATERIALS = ("wooden", "metal", "plastic", "fabric", "leather", "glass")
PG_URL = "postgresql+psycopg://postgres@127.0.0.1:5432/test"


@dataclass(frozen=True)
class Room:
    nodes: tuple[Node, ...]  # in the room frame, ids "o0", "o1", ...


def make_room(seed: int, n: int = 30, points: int = 48) -> Room:
    rng = np.random.default_rng(seed)
    nodes = []
    for i in range(n):
        label = LABELS[int(rng.integers(len(LABELS)))]
        colour = list(COLOURS)[int(rng.integers(len(COLOURS)))]
        material = MATERIALS[int(rng.integers(len(MATERIALS)))]
        size = rng.uniform(0.2, 1.8, 3)
        centre = np.array([*rng.uniform(0, 8, 2), size[2] / 2])
        pts = centre + (rng.random((points, 3)) - 0.5) * size
        rgb = np.clip(np.array(COLOURS[colour]) + rng.integers(-15, 16, (points, 3)), 0, 255)
        nodes.append(Node(
            id=f"o{i}", points=pts.astype(np.float32), colors=rgb.astype(np.uint8),
            caption=f"a {colour} {material} {label} number {i}",
            referrals=(f"the {label} number {i} stands in the room", f"the {colour} {label} {i} is here"),
            box=Box(center=centre, size=size), label=label,
        ))
    return Room(tuple(nodes))


def make_fragment(room: Room, members: Sequence[int], *, map_id: str = "lab", session: str = "robot1",
                  key: str = "", seed: int = 0, prefix: str = "n", modalities: str | None = None) -> Fragment:
    """The room's objects ``members`` in a random frame, node ids ``{prefix}{k}``, with edges between
    consecutive members; ``modalities`` (e.g. "PT") keeps only those."""
    rng = np.random.default_rng(1000 + seed)
    nodes = tuple(room.nodes[m].replace(id=f"{prefix}{k}") for k, m in enumerate(members))
    edges = tuple(Edge(f"{prefix}{k}", f"{prefix}{k + 1}", "next to") for k in range(len(members) - 1))
    fragment = Fragment(nodes=nodes, edges=edges, map_id=map_id, session=session, key=key, frame=f"{session}/odom")
    T = yaw_transform(float(rng.uniform(-np.pi, np.pi)), rng.uniform(-2, 2, 3) * [1, 1, 0])
    fragment = transform_fragment(T, fragment)
    if modalities is not None:
        fragment = fragment.with_modalities(modalities)
    return fragment


@dataclass
class Running:
    server: object  # sgalign_server.service.app.MapServer
    port: int
    client: MapClient
    settings: object

    @property
    def target(self) -> str:
        return f"127.0.0.1:{self.port}"


@contextlib.contextmanager
def running_server(settings, encoder, **client_options) -> Iterator[Running]:  # noqa: ANN001
    from sgalign_server.service.app import create_server

    server, port = create_server(settings, encoder=encoder)
    server.start()
    client = MapClient(f"127.0.0.1:{port}", timeout=20, max_message_bytes=settings.max_message_bytes, **client_options)
    try:
        yield Running(server, port, client, settings)
    finally:
        client.close()
        server.stop(grace=1)


def sqlite_settings(data_dir: Path, **changes):  # noqa: ANN201
    from sgalign_server.service.settings import Settings

    options = {"data_dir": data_dir, "host": "127.0.0.1", "port": 0, "workers": 4, "model": "baseline", **changes}
    return Settings(**options)
