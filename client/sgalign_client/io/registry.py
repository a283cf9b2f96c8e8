"""Which importer reads which file: format names, detection by extension and content, dispatch.

The importers are imported inside the functions, so importing this module (the CLI does, to
list the formats) stays cheap.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Iterable, Sequence

from sgalign_client.fragment import Fragment, ValidationError

#: The formats ``sgalign convert --from`` accepts.
FORMATS: tuple[str, ...] = ("scannet-layouts", "scannet-points", "3rscan", "3dssg", "spark-dsg", "fragment")

#: What a single input file is (finer than a format: companions of a points file included).
KINDS: tuple[str, ...] = ("scannet-layout", "scannet-points", "3rscan-points", "3dssg", "spark-dsg", "fragment",
                          "scanrefer", "nr3d", "3rscan-class-mapping")

_KIND_TO_FORMAT = {"scannet-layout": "scannet-layouts", "scannet-points": "scannet-points",
                   "3rscan-points": "3rscan", "3dssg": "3dssg", "spark-dsg": "spark-dsg", "fragment": "fragment"}


def _json_kind(path: Path) -> str:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise ValidationError(str(path), f"not readable JSON: {e}") from None
    if isinstance(data, list):
        if data and isinstance(data[0], dict) and {"scene_id", "object_id", "description"} <= set(data[0]):
            return "scanrefer"
    elif isinstance(data, dict):
        if isinstance(data.get("scans"), list):
            return "3dssg"
        if isinstance(data.get("objects"), list):
            return "scannet-layout"
        if isinstance(data.get("nodes"), list):
            if any(k in data for k in ("SPARK_DSG_header", "layer_ids", "layer_keys", "mesh_layer_id")):
                return "spark-dsg"
            from sgalign_client.io.fragment_file import is_fragment_file

            if is_fragment_file(path):
                return "fragment"
    raise ValidationError(str(path), "unknown JSON content (not a ScanNet layout, ScanRefer, 3DSSG, spark_dsg or fragment file)")


def _csv_kind(path: Path) -> str:
    with open(path, newline="") as f:
        head = f.read(4096)
    first = head.splitlines()[0] if head else ""
    if {"scan_id", "target_id", "utterance"} <= set(c.strip() for c in first.split(",")):
        return "nr3d"
    if "\nGlobal ID," in head or head.startswith("Global ID,"):
        return "3rscan-class-mapping"
    raise ValidationError(str(path), "unknown CSV content (not Nr3D nor the 3RScan class mapping)")


def detect_kind(path: str | os.PathLike) -> str:
    """What one file is, one of :data:`KINDS`, by extension and, for JSON/CSV, by content."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(2, "no such file", str(path))
    suffix = path.suffix.lower()
    if suffix == ".npz":
        return "scannet-points"
    if suffix == ".npy":
        return "3rscan-points"
    if suffix == ".json":
        return _json_kind(path)
    if suffix == ".csv":
        return _csv_kind(path)
    raise ValidationError(str(path), f"unknown file type {suffix or '(no extension)'}; expected .npz, .npy, .json or .csv")


def detect_format(path: str | os.PathLike) -> str:
    """The format (one of :data:`FORMATS`) of a file that holds a scene graph on its own."""
    kind = detect_kind(path)
    if kind not in _KIND_TO_FORMAT:
        raise ValidationError(str(path), f"a {kind} file holds no scene graph on its own (it joins a points file)")
    return _KIND_TO_FORMAT[kind]


def _check_format(fmt: str) -> str:
    if fmt not in FORMATS:
        raise ValidationError("format", f"unknown format {fmt!r}; choose from {', '.join(FORMATS)}")
    return fmt


def load_fragment(path: str | os.PathLike, fmt: str | None = None, **kw: object) -> Fragment:
    """Load one file as one fragment; ``fmt`` defaults to :func:`detect_format`. Keyword
    arguments go to the importer. For ``3dssg``: ``scan`` (default: the file's first scan) and
    ``split`` (default: all splits of the scan, merged)."""
    fmt = _check_format(fmt or detect_format(path))
    if fmt == "scannet-layouts":
        from sgalign_client.io.scannet import load_scannet_layout

        return load_scannet_layout(path, **kw)  # type: ignore[arg-type]
    if fmt == "scannet-points":
        from sgalign_client.io.scannet import load_scannet_points

        return load_scannet_points(path, **kw)  # type: ignore[arg-type]
    if fmt == "3rscan":
        from sgalign_client.io.rscan import load_3rscan_points

        return load_3rscan_points(path, **kw)  # type: ignore[arg-type]
    if fmt == "3dssg":
        from sgalign_client.io.dssg import load_3dssg, load_3dssg_scan

        scan, split = kw.pop("scan", None), kw.pop("split", None)
        if split is not None:
            return load_3dssg(path, scan, split, **kw)[0]  # type: ignore[arg-type]
        return load_3dssg_scan(path, scan, **kw)  # type: ignore[arg-type]
    if fmt == "spark-dsg":
        from sgalign_client.io.spark_dsg import load_spark_dsg

        return load_spark_dsg(path, **kw)  # type: ignore[arg-type]
    from sgalign_client.io.fragment_file import read_fragment

    return read_fragment(path)


def _sort_inputs(paths: Iterable[str | os.PathLike], allowed: Sequence[str], main: str) -> dict[str, Path]:
    """Tell the inputs apart by content: one ``main`` file plus at most one of each ``allowed`` kind."""
    found: dict[str, Path] = {}
    for p in paths:
        kind = detect_kind(p)
        if kind != main and kind not in allowed:
            raise ValidationError(str(p), f"a {kind} file does not go with {main} input (expected {', '.join((main, *allowed))})")
        if kind in found:
            raise ValidationError(str(p), f"a second {kind} input (already have {found[kind]})")
        found[kind] = Path(p)
    if main not in found:
        raise ValidationError("INPUT", f"needs a {main} file")
    return found


def load_inputs(fmt: str, paths: Sequence[str | os.PathLike], *, scan: str | None = None, split: str | None = None,
                map_id: str = "", session: str = "", key: str = "") -> Fragment:
    """The CLI's inputs -> one fragment. ``scannet-points``: the ``.npz`` plus optional layout
    ``.json``, ScanRefer ``.json`` and Nr3D ``.csv`` (told apart by content); ``3rscan``: the
    ``.npy`` plus optional 3DSSG ``.json`` and class-mapping ``.csv``; other formats: one file.
    ``scan`` selects the 3DSSG scan (or names the scan of a points file), ``split`` a 3DSSG split.
    Non-empty ``map_id``/``session``/``key`` replace the fragment's."""
    fmt = _check_format(fmt)
    if not paths:
        raise ValidationError("INPUT", "no input file given")
    if split is not None and fmt not in ("3dssg", "3rscan"):
        raise ValidationError("split", f"applies to 3dssg and 3rscan input, not {fmt}")
    if scan is not None and fmt not in ("3dssg", "3rscan", "scannet-points"):
        raise ValidationError("scan", f"applies to 3dssg, 3rscan and scannet-points input, not {fmt}")
    if fmt == "scannet-points":
        from sgalign_client.io.scannet import load_scannet_points
        from sgalign_client.io.scannet_text import load_scannet_text

        got = _sort_inputs(paths, ("scannet-layout", "scanrefer", "nr3d"), "scannet-points")
        text = None
        if "scanrefer" in got or "nr3d" in got:
            text = load_scannet_text(got.get("scanrefer"), got.get("nr3d"))
        fragment = load_scannet_points(got["scannet-points"], got.get("scannet-layout"), text, scan_id=scan)
    elif fmt == "3rscan":
        from sgalign_client.io.rscan import load_3rscan_points

        got = _sort_inputs(paths, ("3dssg", "3rscan-class-mapping"), "3rscan-points")
        fragment = load_3rscan_points(got["3rscan-points"], got.get("3dssg"), scan, got.get("3rscan-class-mapping"), split=split)
    else:
        if len(paths) != 1:
            raise ValidationError("INPUT", f"{fmt} takes one input file, got {len(paths)}")
        kw: dict[str, object] = {"scan": scan, "split": split} if fmt == "3dssg" else {}
        fragment = load_fragment(paths[0], fmt, **kw)
    changes = {k: v for k, v in (("map_id", map_id), ("session", session), ("key", key)) if v}
    return fragment.replace(**changes) if changes else fragment
