"""Pairs prepared elsewhere: a folder ``DIR/<pair>/`` per pair, so the benchmark can run on pairs
its own generator never made.

Each pair folder holds ``source.*`` and ``reference.*`` (any format the importers read, chosen by
extension and content: two layout JSONs, two fragment files, two ``.npz``/``.npy`` scans, ...)
and ``truth.json``::

    {"correspondences": [[source_node_id, reference_node_id], ...],
     "overlap": true | false,
     "T_ref_from_src": [[4 x 4]] | null}

Node ids are the ids of the input format (ScanNet objectId, 3RScan objectId, spark_dsg node id);
they are compared as strings. Pair folders are read in sorted order.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Sequence

import numpy as np

from sgalign_client.fragment import Fragment, ValidationError
from sgalign_server.data.pairs import ScenePair


def _load(path: Path) -> Fragment:
    try:
        from sgalign_client.io.registry import load_fragment
    except ImportError:  # the registry is optional here: layouts and fragment files still load
        load_fragment = None
    if load_fragment is not None:
        return load_fragment(path)
    from sgalign_client.io.fragment_file import is_fragment_file, read_fragment
    from sgalign_client.io.scannet import load_scannet_layout

    return read_fragment(path) if is_fragment_file(path) else load_scannet_layout(path)


def _one(folder: Path, stem: str) -> Path:
    found = sorted(p for p in folder.iterdir() if p.is_file() and p.name.split(".")[0] == stem)
    if len(found) != 1:
        raise ValidationError(str(folder), f"needs exactly one {stem}.* file, found {[p.name for p in found]}")
    return found[0]


def _truth(path: Path, source: Fragment, reference: Fragment) -> tuple[tuple[tuple[str, str], ...], bool, np.ndarray | None]:
    where = str(path)
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise ValidationError(where, f"not readable JSON: {e}") from None
    if not isinstance(data, dict):
        raise ValidationError(where, "must be a JSON object")
    corr_raw = data.get("correspondences", [])
    if not isinstance(corr_raw, list):
        raise ValidationError(f"{where}: correspondences", "must be a list of [source_id, reference_id]")
    src_ids, ref_ids = set(source.node_ids), set(reference.node_ids)
    corr = []
    for i, c in enumerate(corr_raw):
        if not isinstance(c, (list, tuple)) or len(c) != 2:
            raise ValidationError(f"{where}: correspondences[{i}]", "must be [source_id, reference_id]")
        s, r = str(c[0]), str(c[1])
        if s not in src_ids:
            raise ValidationError(f"{where}: correspondences[{i}]", f"unknown source node id {s!r}")
        if r not in ref_ids:
            raise ValidationError(f"{where}: correspondences[{i}]", f"unknown reference node id {r!r}")
        corr.append((s, r))
    overlap = data.get("overlap", bool(corr))
    if not isinstance(overlap, bool):
        raise ValidationError(f"{where}: overlap", "must be true or false")
    T_raw = data.get("T_ref_from_src")
    T = None
    if T_raw is not None:
        T = np.asarray(T_raw, dtype=np.float64)
        if T.shape != (4, 4) or not np.isfinite(T).all():
            raise ValidationError(f"{where}: T_ref_from_src", f"must be a finite 4x4 matrix or null, got shape {T.shape}")
    return tuple(sorted(corr)), overlap, T


def load_pairs_dir(path: str | os.PathLike) -> list[ScenePair]:
    """Every pair folder under ``path`` (those holding a ``truth.json``), sorted by name."""
    root = Path(path)
    if not root.is_dir():
        raise ValidationError(str(root), "not a folder of pairs")
    out = []
    for folder in sorted(p for p in root.iterdir() if p.is_dir() and (p / "truth.json").is_file()):
        source = _load(_one(folder, "source"))
        reference = _load(_one(folder, "reference"))
        corr, overlap, T = _truth(folder / "truth.json", source, reference)
        derived = set()
        for f in (source, reference):
            derived |= {v for v in f.attributes.get("derived", "").split(",") if v}
        out.append(ScenePair(source=source, reference=reference, correspondences=corr, overlap=overlap, T_ref_from_src=T,
                             scan_id=folder.name, derived=frozenset(derived), meta={"pair_dir": str(folder)}))
    if not out:
        raise ValidationError(str(root), "holds no pair folder with a truth.json")
    return out


def write_pairs_dir(pairs: Sequence[ScenePair], path: str | os.PathLike) -> list[Path]:
    """Write ``pairs`` as ``path/<NNNN>/{source.json, reference.json, truth.json}`` (fragment files)."""
    from sgalign_client.io.fragment_file import write_fragment

    root = Path(path)
    root.mkdir(parents=True, exist_ok=True)
    folders = []
    for i, p in enumerate(pairs):
        folder = root / f"{i:04d}"
        folder.mkdir(exist_ok=True)
        write_fragment(p.source, folder / "source.json")
        write_fragment(p.reference, folder / "reference.json")
        truth = {"correspondences": [list(c) for c in p.correspondences], "overlap": bool(p.overlap),
                 "T_ref_from_src": None if p.T_ref_from_src is None else np.asarray(p.T_ref_from_src).tolist()}
        (folder / "truth.json").write_text(json.dumps(truth, indent=1))
        folders.append(folder)
    return folders
