"""Matterport3D ``.house`` annotations (ASCII 1.1): the object list of a whole house.

Only the lines a scene graph needs are read:

- ``C category_index mapping_index mapping_name mpcat40_index mpcat40_name ...`` (names use ``#``
  for spaces);
- ``R region_index level_index 0 0 label_code px py pz xlo ylo zlo xhi yhi zhi height ...``;
- ``O object_index region_index category_index px py pz a0x a0y a0z a1x a1y a1z r0 r1 r2 ...``:
  an oriented box with centre p, two unit axes a0, a1 (the third is a0 x a1) and half extents r.

Each object becomes a node with id = str(object_index), the gravity-aligned box (when one box axis
is vertical: exact, yaw from a horizontal axis; otherwise the box of the rotated corners), label =
the category's raw name, attributes ``mpcat40``, ``region`` (index) and ``region_label`` (the
one-letter Matterport region code). Graph only: no points, no text, no edges.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

from sgalign_client.fragment import Box, Fragment, Node, ValidationError


def _oriented_box(center: np.ndarray, a0: np.ndarray, a1: np.ndarray, radii: np.ndarray) -> Box:
    axes = np.stack([a0, a1, np.cross(a0, a1)])  # (3, 3): one box axis per row
    norms = np.linalg.norm(axes, axis=1, keepdims=True)
    axes = axes / np.where(norms > 0, norms, 1.0)
    vertical = np.abs(axes[:, 2])
    k = int(np.argmax(vertical))
    if vertical[k] > 1.0 - 1e-6:
        horizontal = [i for i in range(3) if i != k]
        i, j = horizontal
        yaw = math.atan2(axes[i, 1], axes[i, 0])
        size = 2.0 * np.array([radii[i], radii[j], radii[k]])
        return Box(center=center, size=size, yaw=yaw)
    signs = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=np.float64)
    corners = center + (signs * radii) @ axes  # (8, 3)
    return Box.from_points(corners)


def load_matterport_house(path: str | os.PathLike, *, region: int | None = None, map_id: str = "",
                          session: str = "") -> Fragment:
    """A Matterport3D ``.house`` file -> one node per object (optionally of one ``region``)."""
    path = Path(path)
    lines = path.read_text().splitlines()
    if not lines or not lines[0].startswith("ASCII"):
        raise ValidationError(str(path), "not a Matterport3D .house file (no 'ASCII' header)")
    categories: dict[int, tuple[str, str]] = {}
    regions: dict[int, str] = {}
    objects: list[tuple[int, list[str]]] = []
    for lineno, line in enumerate(lines, start=1):
        tok = line.split()
        if not tok:
            continue
        try:
            if tok[0] == "C":
                categories[int(tok[1])] = (tok[3].replace("#", " "), tok[5].replace("#", " "))
            elif tok[0] == "R":
                regions[int(tok[1])] = tok[5]
            elif tok[0] == "O":
                if len(tok) < 16:
                    raise ValueError(f"{len(tok)} fields, need 16")
                objects.append((lineno, tok))
        except (IndexError, ValueError) as e:
            raise ValidationError(f"{path.name}: line {lineno}", f"bad {tok[0]} line: {e}") from None
    nodes = []
    for lineno, tok in objects:
        try:
            idx, reg, cat = int(tok[1]), int(tok[2]), int(tok[3])
            v = np.array([float(t) for t in tok[4:16]])
            box = _oriented_box(v[0:3], v[3:6], v[6:9], v[9:12])
        except (ValueError, ValidationError) as e:
            raise ValidationError(f"{path.name}: line {lineno}", f"bad O line: {e}") from None
        if region is not None and reg != region:
            continue
        label, mpcat40 = categories.get(cat, ("", ""))
        attrs = {"region": str(reg), "region_label": regions.get(reg, "-"), "mpcat40": mpcat40}
        nodes.append(Node(id=str(idx), box=box, label=label or None, attributes=attrs))
    attrs = {"dataset": "matterport3d-house", "house": path.stem, "regions": str(len(regions))}
    if region is not None:
        attrs["region"] = str(region)
    return Fragment(nodes=tuple(nodes), map_id=map_id, session=session, frame=path.stem, attributes=attrs)
