"""The sub-scan pair protocol (SGAligner's recipe, adapted; see docs/method.md).

From one whole scan (a :class:`Fragment`: synthetic, ScanNet layouts, point clouds):

1. **Region split.** A random direction ``d`` in the floor plane; every object sample (the points,
   or for box-only scans the box centres) is projected on ``d``. The source is the slab
   ``d.x <= q(a)``, the reference the slab ``d.x >= q(b)``, with ``q`` the quantile of the
   projections, ``a ~ U(0.4, 0.9)`` and ``b ~ U(0.1, a)``: two half-spaces with a shared band.
2. **Cropping.** Each object is cropped to each region (:mod:`.regions`): a partial object keeps
   only its points inside, a box is clipped to the region. The size floor drops what is left too
   small: fewer than ``min_points`` points (SGAligner: 50), or for box-only objects less than
   ``min_volume_share`` of the box volume.
3. **Overlap** = share of the source's points that also lie in the reference (for box-only scans:
   share of the source's object volume). Pairs are kept when it lies in ``overlap_range``.
4. **Transform.** The reference is mapped by a random rigid transform ``T_ref_from_src``:
   ``"random"`` rotation about +z uniform in [0, 2pi) and translation uniform in [-2, 2] m per
   axis; ``"identity"``; ``"so3"`` a uniform rotation in SO(3) (boxes then become the
   gravity-aligned boxes of their rotated corners). Optional Gaussian point noise (``noise``, std
   metres) and box noise (``box_noise``, std metres on every centre and size coordinate: two
   robots never annotate one object identically), drawn independently for the two sub-scans.
5. **Ground truth.** Node ids stay the scan's object ids, so the correspondences are ``(id, id)``
   for every id present in both sub-scans. Edges are restricted to surviving nodes. Each
   sub-scan's nodes come in a random order (``shuffle=True``): shared objects must not line up
   by position. Matchers must never compare node ids.

Negatives are sub-scans of two different scans of two different rooms (ScanNet rescans of one
room, ``sceneXXXX_00`` and ``_01``, overlap for real): no correspondences, ``T_ref_from_src`` None.
Everything is deterministic for a seed: one ``np.random.Generator`` drives every choice and the
scans are sorted by scan id first.
"""

from __future__ import annotations

import math
import random
import re
from typing import Iterable, Sequence

import numpy as np

from sgalign_client import geometry
from sgalign_client.fragment import Box, Fragment, Node
from sgalign_server.data.pairs import ScenePair
from sgalign_server.data.regions import Slab, box_share_in, crop_node

TRANSFORMS = ("random", "identity", "so3")
DEFAULT_MIN_POINTS = 50
DEFAULT_MIN_VOLUME_SHARE = 0.2
DEFAULT_OVERLAP_RANGE = (0.1, 0.9)


def set_seed(seed: int) -> None:
    """Seed Python's ``random``, numpy's global generator and (when installed) torch."""
    random.seed(seed)
    np.random.seed(seed % (2**32))
    try:
        import torch  # lazily: the data code must not need torch
    except ImportError:
        return
    torch.manual_seed(seed)


def scan_id_of(scan: Fragment) -> str:
    """The scan's id: attribute ``scan_id``, else its frame, else its key."""
    return scan.attributes.get("scan_id") or scan.frame or scan.key


_SCANNET_SCAN = re.compile(r"^(scene\d{4})_\d{2}$")


def room_of(scan_id: str) -> str:
    """The physical room a scan shows: ScanNet rescans ``sceneXXXX_00``, ``sceneXXXX_01`` share
    ``sceneXXXX`` (they overlap for real, so they never make a negative pair); others are their own."""
    m = _SCANNET_SCAN.match(scan_id)
    return m.group(1) if m else scan_id


def sample_transform(rng: np.random.Generator, kind: str = "random", *, max_translation: float = 2.0) -> np.ndarray:
    """A float64 (4, 4) rigid transform of the given kind (see the module docstring)."""
    if kind not in TRANSFORMS:
        raise ValueError(f"transform: unknown kind {kind!r}; choose from {', '.join(TRANSFORMS)}")
    if kind == "identity":
        return np.eye(4)
    if kind == "random":
        R = geometry.yaw_matrix(float(rng.uniform(0.0, 2.0 * math.pi)))
    else:
        from scipy.spatial.transform import Rotation

        R = Rotation.random(random_state=rng).as_matrix()
    t = rng.uniform(-max_translation, max_translation, size=3)
    return geometry.make_transform(R, t)


def _projections(scan: Fragment, direction: np.ndarray) -> np.ndarray:
    """float64 (K,) projections of the scan's samples on ``direction`` (points, else box centres)."""
    pts = [n.points for n in scan.nodes if n.points is not None]
    if pts:
        xy = np.concatenate([p[:, :2] for p in pts]).astype(np.float64)
    else:
        centres = [geometry.node_centroid(n) for n in scan.nodes]
        xy = np.array([c[:2] for c in centres if c is not None], dtype=np.float64).reshape(-1, 2)
    return xy @ direction


def _has_points(scan: Fragment) -> bool:
    return any(n.points is not None for n in scan.nodes)


def _sub_fragment(scan: Fragment, nodes: list[Node], role: str) -> Fragment:
    ids = {n.id for n in nodes}
    edges = tuple(e for e in scan.edges if e.source in ids and e.target in ids)
    sid = scan_id_of(scan)
    attrs = dict(scan.attributes)
    attrs["scan_id"] = sid
    attrs["subscan"] = role
    return Fragment(nodes=tuple(nodes), edges=edges, map_id=scan.map_id, session=role,
                    key=f"{sid}/{role}", frame=f"{sid}/{role}", timestamp=scan.timestamp,
                    attributes=attrs, limits=scan.limits)


def _add_noise(fragment: Fragment, rng: np.random.Generator, noise: float, box_noise: float = 0.0) -> Fragment:
    if noise <= 0.0 and box_noise <= 0.0:
        return fragment
    nodes = []
    for n in fragment.nodes:
        changes: dict[str, object] = {}
        if noise > 0.0 and n.points is not None:
            jitter = rng.normal(0.0, noise, size=n.points.shape)
            changes["points"] = (n.points.astype(np.float64) + jitter).astype(np.float32)
        if box_noise > 0.0 and n.box is not None:
            changes["box"] = Box(center=n.box.center + rng.normal(0.0, box_noise, 3),
                                 size=np.maximum(n.box.size + rng.normal(0.0, box_noise, 3), 0.01), yaw=n.box.yaw)
        nodes.append(n.replace(**changes) if changes else n)
    return fragment.replace(nodes=tuple(nodes))


def shuffle_nodes(fragment: Fragment, rng: np.random.Generator) -> Fragment:
    """The fragment with its nodes in a random order (edges keep their order), so that node order
    never gives a correspondence away (both sub-scans would otherwise list shared objects in the
    same order, and an index tie-break would score them)."""
    order = rng.permutation(len(fragment.nodes))
    return fragment.replace(nodes=tuple(fragment.nodes[int(i)] for i in order))


def crop_scan(scan: Fragment, slab: Slab, role: str, *, min_points: int = DEFAULT_MIN_POINTS,
              min_volume_share: float = DEFAULT_MIN_VOLUME_SHARE) -> Fragment:
    """The sub-scan of ``scan`` inside ``slab`` (objects cropped, size floor applied)."""
    kept = [r.node for n in scan.nodes
            if (r := crop_node(n, slab, min_points=min_points, min_volume_share=min_volume_share)).node is not None]
    return _sub_fragment(scan, kept, role)


def _random_direction(rng: np.random.Generator) -> np.ndarray:
    phi = float(rng.uniform(0.0, 2.0 * math.pi))
    return np.array([math.cos(phi), math.sin(phi)])


def _split(scan: Fragment, rng: np.random.Generator) -> tuple[Slab, Slab] | None:
    direction = _random_direction(rng)
    s = _projections(scan, direction)
    if len(s) < 2:
        return None
    a = float(rng.uniform(0.4, 0.9))
    b = float(rng.uniform(0.1, a))
    cut_src, cut_ref = np.quantile(s, [a, b])
    return Slab(direction, hi=float(cut_src)), Slab(direction, lo=float(cut_ref))


def _overlap(scan: Fragment, src_slab: Slab, ref_slab: Slab, src_ids: set[str], ref_ids: set[str]) -> float:
    """Share of the source's points (or, without points, object volume) also in the reference."""
    band = src_slab.intersect(ref_slab)
    total = shared = 0.0
    if _has_points(scan):
        for n in scan.nodes:
            if n.id not in src_ids or n.points is None:
                continue
            in_src = src_slab.contains(n.points)
            total += float(in_src.sum())
            if n.id in ref_ids:
                shared += float((in_src & ref_slab.contains(n.points)).sum())
    else:
        for n in scan.nodes:
            if n.id not in src_ids or n.box is None:
                continue
            vol = float(np.prod(n.box.size))
            total += vol * box_share_in(n.box, src_slab)
            if n.id in ref_ids:
                shared += vol * box_share_in(n.box, band)
    return shared / total if total > 0 else 0.0


def make_subscan_pair(scan: Fragment, rng: np.random.Generator, *, transform: str = "random", noise: float = 0.0,
                      box_noise: float = 0.0,
                      min_points: int = DEFAULT_MIN_POINTS, min_volume_share: float = DEFAULT_MIN_VOLUME_SHARE,
                      overlap_range: tuple[float, float] = DEFAULT_OVERLAP_RANGE, min_nodes: int = 2,
                      tries: int = 4, shuffle: bool = True) -> ScenePair | None:
    """Two overlapping sub-scans of ``scan`` and their ground truth, or None.

    Up to ``tries`` region splits are drawn; the first whose overlap lies in ``overlap_range``
    (inclusive) and whose sub-scans keep at least ``min_nodes`` nodes each is returned.
    ``meta`` records ``overlap``, ``direction`` and the two cut positions.
    """
    if transform not in TRANSFORMS:
        raise ValueError(f"transform: unknown kind {transform!r}; choose from {', '.join(TRANSFORMS)}")
    lo, hi = overlap_range
    for _ in range(max(1, tries)):
        split = _split(scan, rng)
        if split is None:
            return None
        src_slab, ref_slab = split
        source = crop_scan(scan, src_slab, "source", min_points=min_points, min_volume_share=min_volume_share)
        reference = crop_scan(scan, ref_slab, "reference", min_points=min_points, min_volume_share=min_volume_share)
        if len(source.nodes) < min_nodes or len(reference.nodes) < min_nodes:
            continue
        src_ids, ref_ids = set(source.node_ids), set(reference.node_ids)
        overlap = _overlap(scan, src_slab, ref_slab, src_ids, ref_ids)
        shared = sorted(src_ids & ref_ids)
        if not shared or not (lo <= overlap <= hi):
            continue
        T = sample_transform(rng, transform)
        source = _add_noise(source, rng, noise, box_noise)
        reference = geometry.transform_fragment(T, _add_noise(reference, rng, noise, box_noise))
        if shuffle:
            source, reference = shuffle_nodes(source, rng), shuffle_nodes(reference, rng)
        meta = {"overlap": overlap, "direction": [float(v) for v in src_slab.direction],
                "cut_source": src_slab.hi, "cut_reference": ref_slab.lo, "transform": transform,
                "noise": noise, "box_noise": box_noise}
        return ScenePair(source=source, reference=reference, correspondences=tuple((i, i) for i in shared),
                         overlap=True, T_ref_from_src=T, scan_id=scan_id_of(scan),
                         derived=_derived_letters(source) | _derived_letters(reference), meta=meta)
    return None


def _side(scan: Fragment, rng: np.random.Generator, role: str, min_points: int, min_volume_share: float,
          min_nodes: int, tries: int = 4) -> Fragment:
    """One side of a random region split drawn exactly as for a positive pair (the source or the
    reference slab by ``role``), so negatives' sub-scans look like positives'; the whole scan when
    no split keeps ``min_nodes`` nodes."""
    for _ in range(tries):
        split = _split(scan, rng)
        if split is None:
            break
        slab = split[0] if role == "source" else split[1]
        sub = crop_scan(scan, slab, role, min_points=min_points, min_volume_share=min_volume_share)
        if len(sub.nodes) >= min_nodes:
            return sub
    return _sub_fragment(scan, list(scan.nodes), role)


def make_negative_pair(scan_a: Fragment, scan_b: Fragment, rng: np.random.Generator, *, transform: str = "random",
                       noise: float = 0.0, box_noise: float = 0.0, min_points: int = DEFAULT_MIN_POINTS,
                       min_volume_share: float = DEFAULT_MIN_VOLUME_SHARE, min_nodes: int = 2,
                       shuffle: bool = True) -> ScenePair:
    """A non-overlapping pair: the source side of a region split of ``scan_a`` against the
    (transformed) reference side of a split of ``scan_b``, both drawn as for positives."""
    ida, idb = scan_id_of(scan_a), scan_id_of(scan_b)
    if room_of(ida) == room_of(idb):
        raise ValueError(f"scan_b: a negative pair needs scans of two different rooms, got {ida!r} and {idb!r}")
    source = _add_noise(_side(scan_a, rng, "source", min_points, min_volume_share, min_nodes), rng, noise, box_noise)
    reference = _add_noise(_side(scan_b, rng, "reference", min_points, min_volume_share, min_nodes), rng, noise, box_noise)
    reference = geometry.transform_fragment(sample_transform(rng, transform), reference)
    if shuffle:
        source, reference = shuffle_nodes(source, rng), shuffle_nodes(reference, rng)
    return ScenePair(source=source, reference=reference, correspondences=(), overlap=False, T_ref_from_src=None,
                     scan_id=f"{ida}|{idb}", derived=_derived_letters(source) | _derived_letters(reference),
                     meta={"overlap": 0.0, "transform": transform, "noise": noise, "box_noise": box_noise})


# -- many pairs ------------------------------------------------------------------------------------

def _derived_letters(fragment: Fragment) -> frozenset[str]:
    value = fragment.attributes.get("derived", "")
    return frozenset(v.strip() for v in value.split(",") if v.strip())


DERIVE_ORDER = ("S", "T", "R")  # structure first: referrals read the same geometry, captions do not need it


def parse_derive(derive: Iterable[str] | str) -> list[str]:
    """``"S,R,T"``, ``"SRT"`` or an iterable of letters -> the letters in derivation order;
    raises ValueError naming ``derive`` for anything not derivable."""
    raw = derive.replace(",", "").replace("+", "").replace(" ", "") if isinstance(derive, str) else "".join(map(str, derive))
    wanted = {c.upper() for c in raw}
    bad = sorted(wanted - set(DERIVE_ORDER))
    if bad:
        raise ValueError(f"derive: cannot derive {bad}; derivable modalities are {', '.join(DERIVE_ORDER)}")
    return [c for c in DERIVE_ORDER if c in wanted]


def derive_fragment(fragment: Fragment, letters: Iterable[str], rng: np.random.Generator, text=None, *,
                    overwrite: bool = False) -> Fragment:
    """Apply the derivers named by ``letters`` (S structure edges, T captions, R referrals) and,
    when ``text`` is given, attach the real sentences (see :mod:`.derive`). With ``overwrite``
    the derivers replace what the fragment already has (e.g. whole-scene referrals of a
    synthetic scene, re-derived from what one sub-scan sees)."""
    from sgalign_server.data import derive as d  # the derivers are optional for the protocol

    wanted = set(parse_derive(letters))
    if text is not None:
        fragment = d.attach_real_text(fragment, text)
    if "S" in wanted:
        fragment = d.derive_structure_edges(fragment, overwrite=overwrite)
    if "T" in wanted:
        fragment = d.derive_captions(fragment, rng, overwrite=overwrite)
    if "R" in wanted:
        fragment = d.derive_referrals(fragment, rng, overwrite=overwrite)
    return fragment


def _with_derived(pair: ScenePair, letters: Sequence[str], rng: np.random.Generator, text,
                  overwrite: bool = False) -> ScenePair:
    if not letters and text is None:
        return pair
    source = derive_fragment(pair.source, letters, rng, text, overwrite=overwrite)
    reference = derive_fragment(pair.reference, letters, rng, text, overwrite=overwrite)
    return ScenePair(source=source, reference=reference, correspondences=pair.correspondences, overlap=pair.overlap,
                     T_ref_from_src=pair.T_ref_from_src, scan_id=pair.scan_id,
                     derived=_derived_letters(source) | _derived_letters(reference), meta=pair.meta)


def make_pairs(scans: Sequence[Fragment], n_pairs: int, seed: int, *, negatives: bool = True,
               transform: str = "random", derive: Iterable[str] = (), text=None, noise: float = 0.0,
               box_noise: float = 0.0,
               min_points: int = DEFAULT_MIN_POINTS, min_volume_share: float = DEFAULT_MIN_VOLUME_SHARE,
               overlap_range: tuple[float, float] = DEFAULT_OVERLAP_RANGE, max_attempts: int | None = None,
               overwrite_derived: bool = False) -> list[ScenePair]:
    """``n_pairs`` positives (scans drawn in a seeded order, retried until enough) followed by as
    many negatives (two different scans each) when ``negatives``.

    ``derive`` names modalities (letters S, T, R) derived per sub-scan after cropping, i.e. from
    what each robot actually sees; ``text`` (a mapping ``{(scan_id, object_id): [sentences]}`` or
    what ``load_scannet_text`` returns) attaches real sentences. Each pair records the derived
    letters in ``ScenePair.derived``; ``overwrite_derived`` lets the derivers replace what the
    sub-scans already carry. Deterministic for ``seed``.

    Raises ValueError when the scans cannot give ``n_pairs`` positives in ``max_attempts`` draws
    (default ``50 * n_pairs + 100``), or negatives are asked for fewer than two distinct scans.
    """
    if n_pairs < 0:
        raise ValueError(f"n_pairs: must be >= 0, got {n_pairs}")
    if not scans:
        raise ValueError("scans: no scan given")
    letters = parse_derive(derive)
    ordered = sorted(scans, key=scan_id_of)
    rng = np.random.default_rng(seed)
    opts = dict(transform=transform, noise=noise, box_noise=box_noise, min_points=min_points,
                min_volume_share=min_volume_share)
    positives: list[ScenePair] = []
    attempts, limit = 0, (50 * n_pairs + 100) if max_attempts is None else max_attempts
    order = rng.permutation(len(ordered))
    while len(positives) < n_pairs:
        if attempts >= limit:
            raise ValueError(f"scans: only {len(positives)} of {n_pairs} positive pairs in {attempts} attempts "
                             f"(overlap_range={overlap_range}); the scans are too small or too few")
        scan = ordered[order[attempts % len(order)]]
        attempts += 1
        pair = make_subscan_pair(scan, rng, overlap_range=overlap_range, **opts)
        if pair is not None:
            positives.append(_with_derived(pair, letters, rng, text, overwrite_derived))
    out = positives
    if negatives and n_pairs:
        rooms = [room_of(scan_id_of(s)) for s in ordered]
        if len(set(rooms)) < 2:
            raise ValueError("scans: negative pairs need scans of at least two distinct rooms (pass negatives=False)")
        for _ in range(n_pairs):
            while True:
                i, j = rng.choice(len(ordered), size=2, replace=False)
                if rooms[i] != rooms[j]:
                    break
            pair = make_negative_pair(ordered[i], ordered[j], rng, **opts)
            out.append(_with_derived(pair, letters, rng, text, overwrite_derived))
    return out
