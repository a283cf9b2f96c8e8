"""Made-up ScanNet-style layout files for the evaluate tests (never real data)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np


def write_layouts(folder: Path, n_scans: int = 3, n_objects: int = 24, seed: int = 0, first_scene: int = 9990,
                  scene_step: int = 1) -> None:
    """Small layout JSONs, a room of random boxes each, named ``scene{first_scene + s * scene_step}_00``.

    The scene number picks the split (``sgalign_server.data.splits``): 9990.. is train, a step of
    10 from 9907 gives validation scans."""
    rng = np.random.default_rng(seed)
    labels = ["chair", "table", "lamp", "bed", "shelf", "sofa", "desk", "cabinet"]
    folder.mkdir(parents=True, exist_ok=True)
    for s in range(n_scans):
        objects = []
        for i in range(n_objects):
            size = rng.uniform(0.2, 1.5, 3)
            centre = np.array([*rng.uniform(-3, 3, 2), size[2] / 2])
            objects.append({"id": i, "label": labels[int(rng.integers(len(labels)))], "bbox_center": centre.tolist(),
                            "bbox_size": size.tolist(), "rgb": rng.integers(0, 255, 3).tolist()})
        scene = f"scene{first_scene + s * scene_step:04d}_00"
        (folder / f"{scene}.json").write_text(json.dumps({"scene": scene, "objects": objects}))
