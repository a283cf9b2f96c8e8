"""Derived modalities: produce a modality a dataset lacks, explicitly and on record.

Each deriver returns a new :class:`Fragment` and adds the letter of what it derived to the
fragment attribute ``derived`` (comma-separated, sorted: ``"R,S"``), so a benchmark can state
which modalities were derived rather than given. By default a deriver never replaces what the
data gives (``overwrite=False``): nodes that already carry the modality keep it, and the letter is
recorded only when something was derived.

- :func:`derive_structure_edges` (S): support ("standing on", "lying on", "supported by"),
  contact ("touching", "attached to") and nearest neighbours ("close by"), from boxes or points.
- :func:`derive_referrals` (R): Sr3D-style sentences with VIEW-INDEPENDENT relations only (the
  two robots' frames differ, so "left of" would be meaningless): on / supporting, above / below,
  next to, between, closest / farthest among same-class instances.
- :func:`derive_captions` (T): label, colour name and size class ("a large brown wooden table";
  a material word only where the node's ``material`` attribute gives one, a use only where its
  ``affordance`` attribute does: "..., used for sitting").
- :func:`attach_real_text`: real ScanRefer / Nr3D sentences for the objects that have them
  (not derived: recorded in the attribute ``real_text`` instead).

Every choice of template comes from the ``rng`` passed in, so output is deterministic for it.
"""

from __future__ import annotations

from collections import Counter
from typing import Iterable, Mapping

import numpy as np

from sgalign_client.fragment import Edge, Fragment, Node
from sgalign_server.data.colour_names import colour_name
from sgalign_server.data.spatial import between_triples, node_extent, spatial_layout

DERIVED_ATTRIBUTE = "derived"


def _marked(attributes, letters: Iterable[str], attribute: str = DERIVED_ATTRIBUTE) -> dict[str, str]:
    attrs = dict(attributes)
    have = {v.strip() for v in attrs.get(attribute, "").split(",") if v.strip()}
    attrs[attribute] = ",".join(sorted(have | set(letters)))
    return attrs


def mark_derived(fragment: Fragment, letters: Iterable[str], attribute: str = DERIVED_ATTRIBUTE) -> Fragment:
    """``fragment`` with ``letters`` added to its comma-separated attribute ``attribute``."""
    attrs = _marked(fragment.attributes, letters, attribute)
    return fragment if attrs == dict(fragment.attributes) else fragment.replace(attributes=attrs)


def _with(fragment: Fragment, letters: Iterable[str], attribute: str = DERIVED_ATTRIBUTE, **changes) -> Fragment:
    """One validated copy with ``changes`` and the letters marked (validation is the costly part)."""
    letters = set(letters)
    if letters:
        changes["attributes"] = _marked(fragment.attributes, letters, attribute)
    return fragment.replace(**changes) if changes else fragment


# -- S: structure edges ----------------------------------------------------------------------------

def derive_structure_edges(fragment: Fragment, *, k_nearest: int = 3, touch_gap: float = 0.05,
                           hanging_height: float = 0.3, overwrite: bool = False) -> Fragment:
    """Structure edges from geometry.

    - i ``standing on`` j: i rests on j's top (see :mod:`.spatial`); ``lying on`` when i is flat
      (height below 0.3 of its smaller footprint side); ``supported by`` when i rests on j but less
      than 80 % of its footprint is over j.
    - i ``attached to`` j: the boxes touch (gap <= ``touch_gap``), i rests on nothing and hangs
      at least ``hanging_height`` above the lowest object, and j rises from the floor and is at
      least 1 m and at least as tall (a picture on a wall); otherwise touching pairs get one ``touching`` edge (from the earlier node).
    - i ``close by`` j for i's ``k_nearest`` nearest neighbours (floor-plane centre distance) that
      no other edge links yet.

    A fragment that already has edges is returned unchanged unless ``overwrite``.
    """
    if fragment.edges and not overwrite:
        return fragment
    lay = spatial_layout(fragment)
    k = len(lay.ids)
    edges: list[Edge] = []
    linked = np.zeros((k, k), dtype=bool)
    height = lay.hi[:, 2] - lay.lo[:, 2]
    side = np.minimum(lay.hi[:, 0] - lay.lo[:, 0], lay.hi[:, 1] - lay.lo[:, 1])
    for i, j in zip(*np.nonzero(lay.on)):
        if lay.footprint_share[i, j] < 0.8:
            rel = "supported by"
        elif height[i] < 0.3 * side[i]:
            rel = "lying on"
        else:
            rel = "standing on"
        edges.append(Edge(lay.ids[i], lay.ids[j], rel))
        linked[i, j] = linked[j, i] = True
    resting = lay.on.any(axis=1)
    touching = (lay.gap <= touch_gap) & ~linked
    np.fill_diagonal(touching, False)
    for i, j in zip(*np.nonzero(np.triu(touching))):
        for a, b in ((i, j), (j, i)):
            anchored = lay.lo[b, 2] <= lay.floor_z + 0.15 and height[b] >= max(1.0, height[a])
            hangs = not resting[a] and lay.lo[a, 2] > lay.floor_z + hanging_height and anchored
            if hangs:
                edges.append(Edge(lay.ids[a], lay.ids[b], "attached to"))
                break
        else:
            edges.append(Edge(lay.ids[i], lay.ids[j], "touching"))
        linked[i, j] = linked[j, i] = True
    if k > 1 and k_nearest > 0:
        order = np.argsort(lay.dist + np.eye(k) * 1e12, axis=1, kind="stable")[:, :min(k_nearest, k - 1)]
        for i in range(k):
            for j in order[i]:
                if not linked[i, j]:
                    edges.append(Edge(lay.ids[i], lay.ids[int(j)], "close by"))
                    linked[i, j] = True
    limit = fragment.limits.max_edges
    return _with(fragment, "S", edges=tuple(edges[:limit]))


# -- R: referrals ----------------------------------------------------------------------------------

_TEMPLATES: dict[str, tuple[str, ...]] = {
    "on": ("the {t} on the {a}", "the {t} standing on the {a}", "the {t} that sits on top of the {a}",
           "{at} resting on the {a}", "the {t} placed on the {a}", "find the {t} on top of the {a}"),
    "supporting": ("the {t} with the {a} on it", "the {t} that holds the {a}", "the {t} under the {a}",
                   "the {t} supporting the {a}", "the {t} the {a} is placed on"),
    "above": ("the {t} above the {a}", "the {t} hanging over the {a}", "the {t} that is higher up than the {a}",
              "the {t} located over the {a}"),
    "below": ("the {t} below the {a}", "the {t} beneath the {a}", "the {t} underneath the {a}",
              "the {t} that is lower than the {a}"),
    "next to": ("the {t} next to the {a}", "the {t} beside the {a}", "the {t} near the {a}",
                "the {t} close to the {a}", "the {t} by the {a}", "the {t} right next to the {a}",
                "{at} that is adjacent to the {a}"),
    "between": ("the {t} between the {a} and the {b}", "the {t} in between the {a} and the {b}",
                "the {t} located between the {a} and the {b}", "the {t} that stands between the {a} and the {b}"),
    "between two": ("the {t} between two {as_}", "the {t} in between the two {as_}", "the {t} located between two {as_}"),
    "closest": ("the {t} closest to the {a}", "the {t} nearest to the {a}", "of all the {ts}, the one closest to the {a}",
                "the {t} that is closest to the {a}"),
    "farthest": ("the {t} farthest from the {a}", "the {t} furthest away from the {a}",
                 "of all the {ts}, the one farthest from the {a}", "the {t} that is most distant from the {a}"),
}


def _plural(word: str) -> str:
    if word.endswith("s") or word.endswith("x") or word.endswith("ch") or word.endswith("sh"):
        return word if word.endswith("s") else word + "es"
    return word + "s"


def _referral_candidates(lay, near_gap: float, k_near: int) -> list[list[tuple]]:
    """Per target index: the (relation, anchor, second anchor or None) it can be referred by."""
    k = len(lay.ids)
    cands: list[list[tuple]] = [[] for _ in range(k)]
    labels = np.array(lay.labels, dtype=object)
    wide = lay.flat & (lay.area > 3.0)  # floors, ceilings: "below the ceiling", "near the floor" say nothing
    for i, j in zip(*np.nonzero(lay.on)):
        cands[i].append(("on", j, None))
        cands[j].append(("supporting", i, None))
    for i, j in zip(*np.nonzero(lay.above & ~wide[:, None] & ~wide[None, :])):
        cands[i].append(("above", j, None))
        cands[j].append(("below", i, None))
    for i in range(k):
        order = [int(j) for j in np.argsort(lay.dist[i], kind="stable") if j != i and not wide[j]][:k_near]
        for j in order:
            if lay.gap[i, j] <= near_gap and not lay.on[i, j] and not lay.on[j, i] and labels[j] != labels[i]:
                cands[i].append(("next to", j, None))
        same = np.nonzero(labels == labels[i])[0]
        if len(same) >= 2:  # closest / farthest only disambiguate among instances of one class
            for j in order:
                if labels[j] == labels[i]:
                    continue
                d = lay.dist[same, j]
                if same[np.argmin(d)] == i and np.sort(d)[1] - d.min() > 0.2:
                    cands[i].append(("closest", j, None))
                if same[np.argmax(d)] == i and d.max() - np.sort(d)[-2] > 0.2:
                    cands[i].append(("farthest", j, None))
    for t, a, b in between_triples(lay):
        if labels[a] != labels[t] and labels[b] != labels[t]:
            cands[t].append(("between two" if labels[a] == labels[b] else "between", a, b))
    return cands


def derive_referrals(fragment: Fragment, rng: np.random.Generator, *, per_node: int = 3, near_gap: float = 0.5,
                     k_near: int = 6, overwrite: bool = False) -> Fragment:
    """Up to ``per_node`` distinct referrals per node, from view-independent relations (see the
    module docstring), each rendered with a template drawn from ``rng``. Relations to anchors of
    a class unique in the fragment come first (they single out one object). Nodes without any
    relation (or without geometry) get none."""
    lay = spatial_layout(fragment)
    cands = _referral_candidates(lay, near_gap, k_near)
    index = {nid: i for i, nid in enumerate(lay.ids)}
    counts = Counter(lay.labels)
    wide = lay.flat & (lay.area > 3.0)
    nodes, derived = [], False
    for n in fragment.nodes:
        i = index.get(n.id)
        if i is None or not cands[i] or (n.referrals and not overwrite):
            nodes.append(n)
            continue
        # Sr3D's preference: anchors whose class is unique in the scene name one object ("the
        # lamp on the desk"); anchors of a repeated class ("next to the wall") and floors ("on
        # the floor" fits every chair) come after them
        cand = cands[i]
        unique = np.array([counts[lay.labels[a]] == 1 and not wide[a] and (b is None or counts[lay.labels[b]] == 1)
                           for _, a, b in cand])
        perm = rng.permutation(len(cand))
        picks = np.concatenate([perm[unique[perm]], perm[~unique[perm]]])
        sentences: list[str] = []
        for p in picks:
            rel, a, b = cand[int(p)]
            templates = _TEMPLATES[rel]
            t = lay.labels[i]
            s = templates[int(rng.integers(len(templates)))].format(
                t=t, at=f"{_article(t)} {t}", ts=_plural(t), a=lay.labels[a], as_=_plural(lay.labels[a]), b=lay.labels[b] if b is not None else "")
            if s not in sentences:
                sentences.append(s)
            if len(sentences) >= per_node:
                break
        nodes.append(n.replace(referrals=tuple(sentences[: fragment.limits.max_referrals])))
        derived = True
    return _with(fragment, "R", nodes=tuple(nodes)) if derived else fragment


# -- T: captions -----------------------------------------------------------------------------------

def node_colour(node: Node) -> np.ndarray | None:
    """uint8 (3,): the attribute ``rgb`` ("r,g,b") if present, else the mean point colour."""
    value = node.attributes.get("rgb")
    if value:
        try:
            return np.clip(np.array([float(v) for v in value.split(",")]), 0, 255).astype(np.uint8)
        except ValueError:
            pass
    if node.colors is not None and len(node.colors):
        return node.colors.astype(np.float64).mean(axis=0).round().astype(np.uint8)
    return None


def size_class(extent: np.ndarray) -> str:
    """'tiny', 'small', 'medium-sized', 'large' or 'huge' by the largest side (metres)."""
    m = float(np.max(extent))
    for limit, name in ((0.2, "tiny"), (0.5, "small"), (1.2, "medium-sized"), (2.5, "large")):
        if m < limit:
            return name
    return "huge"


def _article(word: str) -> str:
    return "an" if word[:1].lower() in "aeiou" else "a"


def _caption(label: str, adjectives: list[str], rng: np.random.Generator, affordance: str = "") -> str:
    if not adjectives:
        forms = [f"{_article(label)} {label}", f"this is {_article(label)} {label}", f"the {label}"]
    else:
        joined = " ".join(adjectives)
        listed = adjectives[0] if len(adjectives) == 1 else ", ".join(adjectives[:-1]) + " and " + adjectives[-1]
        forms = [f"{_article(joined)} {joined} {label}", f"the {label} is {listed}", f"{_article(label)} {label} that is {listed}",
                 f"this is {_article(joined)} {joined} {label}", f"{label}, {listed}"]
    caption = forms[int(rng.integers(len(forms)))]
    if affordance and rng.random() < 0.5:
        tails = [f", used for {affordance}", f" for {affordance}", f", good for {affordance}"]
        caption += tails[int(rng.integers(len(tails)))]
    return caption


def derive_captions(fragment: Fragment, rng: np.random.Generator, *, overwrite: bool = False) -> Fragment:
    """A caption per node from its size class, colour name, material attribute and label."""
    nodes, derived = [], False
    for n in fragment.nodes:
        if n.caption is not None and not overwrite:
            nodes.append(n)
            continue
        adjectives = []
        ext = node_extent(n)
        if ext is not None:
            adjectives.append(size_class(ext[1] - ext[0]))
        rgb = node_colour(n)
        if rgb is not None:
            adjectives.append(colour_name(rgb))
        if n.attributes.get("material"):
            adjectives.append(n.attributes["material"])
        label = (n.label or "object").strip() or "object"
        nodes.append(n.replace(caption=_caption(label, adjectives, rng, n.attributes.get("affordance", ""))))
        derived = True
    return _with(fragment, "T", nodes=tuple(nodes)) if derived else fragment


# -- real text -------------------------------------------------------------------------------------

def _sentence_map(text, scan_id: str) -> dict[str, list[str]]:
    """{object_id: sentences} of one scan from the accepted text forms (see attach_real_text)."""
    if hasattr(text, "for_scan"):
        text = text.for_scan(scan_id)
    if not isinstance(text, Mapping):
        raise TypeError(f"text: expected a mapping of sentences, got {type(text).__name__}")
    out: dict[str, list[str]] = {}
    if scan_id in text and isinstance(text[scan_id], Mapping):
        text = {(scan_id, k): v for k, v in text[scan_id].items()}
    for key, sentences in text.items():
        if isinstance(key, tuple) and len(key) == 2:
            if str(key[0]) != scan_id:
                continue
            oid = str(key[1])
        else:
            oid = str(key)
        if isinstance(sentences, str):
            sentences = [sentences]
        out.setdefault(oid, []).extend(str(s).strip() for s in sentences if str(s).strip())
    return out


def attach_real_text(fragment: Fragment, text, *, as_caption: bool = False) -> Fragment:
    """Attach the real human sentences (ScanRefer descriptions, Nr3D utterances) of each object.

    ``text`` is what :func:`sgalign_client.io.scannet_text.load_scannet_text` returns (then its
    rule applies: the first ScanRefer description is the caption when the node has none, the
    other sentences are referrals), or a plain mapping ``{(scan_id, object_id): [sentences]}``,
    ``{scan_id: {object_id: [sentences]}}`` or ``{object_id: [sentences]}`` (this scan only), whose
    sentences become referrals (they place the object in its scene); with ``as_caption`` the first
    one also becomes the caption when the node has none. Existing referrals are kept first.
    Records ``real_text`` = "R" (and "T" when captions were attached), not ``derived``.
    """
    scan_id = fragment.attributes.get("scan_id") or fragment.frame
    lim = fragment.limits
    if hasattr(text, "caption_and_referrals"):
        per_node = {n.id: text.caption_and_referrals(scan_id, n.id) for n in fragment.nodes}
    else:
        sentences = _sentence_map(text, scan_id)
        per_node = {oid: ((ss[0] if as_caption and ss else None), tuple(ss)) for oid, ss in sentences.items()}
    nodes, got = [], set()
    for n in fragment.nodes:
        caption, real = per_node.get(n.id, (None, ()))
        real = [r[: lim.max_string] for r in real]
        changes: dict[str, object] = {}
        if real:
            changes["referrals"] = tuple(dict.fromkeys([*n.referrals, *real]))[: lim.max_referrals]
            got.add("R")
        if caption and n.caption is None:
            changes["caption"] = caption[: lim.max_string]
            got.add("T")
        nodes.append(n.replace(**changes) if changes else n)
    return _with(fragment, got, attribute="real_text", nodes=tuple(nodes)) if got else fragment
