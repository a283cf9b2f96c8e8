"""Human-written ScanNet object descriptions (ScanRefer JSON, Nr3D CSV) -> captions and referrals.

Both datasets key a sentence by (ScanNet scan id, ScanNet objectId), the ids the layouts and the
labelled point clouds use, so text joins a fragment by node id.

How sentences become modalities (the rule every importer here uses):

- **caption** (T): the first ScanRefer description of the object (lowest ``ann_id``). ScanRefer
  descriptions describe the object's appearance *and* its context ("a brown wooden chair. it is
  at the end of the table"), so the first one is the closest thing to a caption the data has.
- **referrals** (R): every other ScanRefer description of the object (by ``ann_id``), then every
  Nr3D utterance (in file order). Nr3D utterances are referring expressions written to tell the
  target from same-class distractors, i.e. referrals by construction.
- An object with only Nr3D text gets referrals and no caption.

Order is deterministic: ScanRefer by numeric ``ann_id`` (file order breaks ties), Nr3D by file order.
"""

from __future__ import annotations

import csv
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping

from sgalign_client.fragment import DEFAULT_LIMITS, Fragment, ValidationError

SCANREFER = "scanrefer"
NR3D = "nr3d"


@dataclass(frozen=True)
class Sentence:
    """One description of one object. ``source`` is ``"scanrefer"`` or ``"nr3d"``; ``ann_id`` is
    ScanRefer's annotation id (Nr3D: the row's ``stimulus_id``)."""

    text: str
    source: str
    ann_id: str = ""


@dataclass(frozen=True)
class SceneText:
    """An index ``(scan_id, object_id) -> sentences`` (ScanRefer first, by ann_id; then Nr3D).

    ``object_id`` is the ScanNet objectId as a string (the node id the ScanNet importers give).
    """

    sentences: Mapping[tuple[str, str], tuple[Sentence, ...]] = field(default_factory=dict)

    def for_object(self, scan_id: str, object_id: str | int) -> tuple[Sentence, ...]:
        return self.sentences.get((str(scan_id), str(object_id)), ())

    def caption_and_referrals(self, scan_id: str, object_id: str | int) -> tuple[str | None, tuple[str, ...]]:
        """The caption (first ScanRefer description, or None) and the referrals (the rest)."""
        sents = self.for_object(scan_id, object_id)
        refer = [s.text for s in sents if s.source == SCANREFER]
        nr3d = [s.text for s in sents if s.source == NR3D]
        caption = refer[0] if refer else None
        return caption, tuple(refer[1:] + nr3d)

    @property
    def scans(self) -> list[str]:
        """Every scan id with at least one sentence, sorted."""
        return sorted({scan for scan, _ in self.sentences})

    def objects(self, scan_id: str) -> list[str]:
        """The object ids of one scan that have text, sorted numerically."""
        return sorted((o for s, o in self.sentences if s == scan_id), key=_numeric_key)

    def __len__(self) -> int:
        return sum(len(v) for v in self.sentences.values())


def _numeric_key(value: str) -> tuple[int, int | str]:
    return (0, int(value)) if value.lstrip("-").isdigit() else (1, value)


def _clean(text: object) -> str:
    return " ".join(str(text).split())


def read_scanrefer(path: str | os.PathLike) -> list[tuple[str, str, Sentence]]:
    """ScanRefer JSON (a list of ``{scene_id, object_id, ann_id, description, ...}``) ->
    ``(scan_id, object_id, Sentence)`` in file order."""
    path = Path(path)
    try:
        rows = json.loads(path.read_text())
    except ValueError as e:
        raise ValidationError(str(path), f"not valid JSON: {e}") from None
    if not isinstance(rows, list):
        raise ValidationError(str(path), "not a ScanRefer file (needs a JSON list of descriptions)")
    out = []
    for i, row in enumerate(rows):
        try:
            scan, obj, text = str(row["scene_id"]), str(int(row["object_id"])), _clean(row["description"])
            ann = str(row.get("ann_id", ""))
        except (KeyError, TypeError, ValueError) as e:
            raise ValidationError(f"{path.name}: [{i}]", f"bad ScanRefer row: {e!r}") from None
        if text:
            out.append((scan, obj, Sentence(text=text, source=SCANREFER, ann_id=ann)))
    return out


def read_nr3d(path: str | os.PathLike) -> list[tuple[str, str, Sentence]]:
    """Nr3D CSV (columns ``scan_id, target_id, utterance``, ...) -> ``(scan_id, object_id, Sentence)``."""
    path = Path(path)
    out = []
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        missing = {"scan_id", "target_id", "utterance"} - set(reader.fieldnames or ())
        if missing:
            raise ValidationError(str(path), f"not an Nr3D file: missing columns {sorted(missing)}")
        for i, row in enumerate(reader):
            try:
                scan, obj, text = row["scan_id"], str(int(row["target_id"])), _clean(row["utterance"])
            except (TypeError, ValueError) as e:
                raise ValidationError(f"{path.name}: row {i + 2}", f"bad Nr3D row: {e!r}") from None
            if text:
                out.append((scan, obj, Sentence(text=text, source=NR3D, ann_id=row.get("stimulus_id", ""))))
    return out


def load_scannet_text(scanrefer_json: str | os.PathLike | None = None,
                      nr3d_csv: str | os.PathLike | None = None) -> SceneText:
    """Index ScanRefer and/or Nr3D sentences by (scan id, object id); see the module doc for order."""
    refer: dict[tuple[str, str], list[tuple[tuple[int, int | str], int, Sentence]]] = {}
    nr3d: dict[tuple[str, str], list[Sentence]] = {}
    if scanrefer_json is not None:
        for pos, (scan, obj, s) in enumerate(read_scanrefer(scanrefer_json)):
            refer.setdefault((scan, obj), []).append((_numeric_key(s.ann_id), pos, s))
    if nr3d_csv is not None:
        for scan, obj, s in read_nr3d(nr3d_csv):
            nr3d.setdefault((scan, obj), []).append(s)
    index = {}
    for key in sorted(set(refer) | set(nr3d)):
        ordered = [s for _, _, s in sorted(refer.get(key, []), key=lambda t: (t[0], t[1]))]
        index[key] = tuple(ordered + nr3d.get(key, []))
    return SceneText(sentences=index)


def _fit(texts: tuple[str, ...], max_count: int, max_chars: int) -> tuple[str, ...]:
    return tuple(t[:max_chars] for t in texts[:max_count])


def text_for_node(text: SceneText, scan_id: str, node_id: str) -> tuple[str | None, tuple[str, ...]]:
    """Caption and referrals for one node, cut to the default fragment limits (64 referrals,
    2,000 characters each) so a heavily described object still validates."""
    caption, referrals = text.caption_and_referrals(scan_id, node_id)
    lim = DEFAULT_LIMITS
    if caption is not None:
        caption = caption[: lim.max_string]
    return caption, _fit(referrals, lim.max_referrals, lim.max_string)


def attach_text(fragment: Fragment, text: SceneText, scan_id: str | None = None, *, overwrite: bool = False) -> Fragment:
    """Give each node (id = ScanNet objectId) of ``fragment`` its caption and referrals.

    ``scan_id`` defaults to the fragment attribute ``scan_id``. Existing captions/referrals are
    kept unless ``overwrite``. Nodes without text are unchanged. The fragment attribute
    ``text_sources`` records which datasets gave text (e.g. ``"scanrefer,nr3d"``).
    """
    scan = scan_id if scan_id is not None else fragment.attributes.get("scan_id", "")
    if not scan:
        raise ValidationError("attributes['scan_id']", "unknown scan: pass scan_id to join text by (scan, object id)")
    nodes, sources = [], set()
    for node in fragment.nodes:
        caption, referrals = text_for_node(text, scan, node.id)
        changes: dict[str, object] = {}
        if caption is not None and (overwrite or node.caption is None):
            changes["caption"] = caption
        if referrals and (overwrite or not node.referrals):
            changes["referrals"] = referrals
        if changes:
            sources.update(s.source for s in text.for_object(scan, node.id))
            node = node.replace(**changes)
        nodes.append(node)
    attrs = dict(fragment.attributes)
    if sources:
        attrs["text_sources"] = ",".join(s for s in (SCANREFER, NR3D) if s in sources)
    return fragment.replace(nodes=tuple(nodes), attributes=attrs)
