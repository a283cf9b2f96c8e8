"""A non-learned baseline matcher: hand-made, rigid-invariant node descriptors plus a geometric check.

It stands in for the learned encoder (issue 3) so the benchmark runs end to end, and it stays as
the floor any model must beat. Each node gets one vector built from blocks; each block is
L2-normalised and scaled by ``sqrt(weight)``, so the cosine of two descriptors is the
weight-averaged cosine of the blocks both have (a block a node lacks is zero):

============  ===============================================================  =========
block         from                                                              weight
============  ===============================================================  =========
size          box extents (horizontal max, horizontal min, vertical), else the  1.0
              geometry's principal horizontal extents and z range; log-space
              soft bins
height        object bottom and top above the fragment's floor (min z over all  0.7
              nodes' boxes, points and meshes); linear soft bins over 0..3 m
colour        mean colour: ``attributes["rgb"]`` ("r,g,b") or the mean point    0.5
              colour; soft bins per channel
shape         the geometry's principal-axis spreads (sorted) and linearity /    0.7
              planarity / scattering; present only with a point cloud or mesh
text          hashed bag of words of the label hint and the caption             1.0
referrals     hashed bag of words of the referrals                              0.6
context       hashed labels of the 4 nearest other nodes, weighted exp(-d/1 m)  0.6
============  ===============================================================  =========

A node's *geometry* is its point cloud, else :data:`MESH_SAMPLES` points drawn uniformly by area
on its mesh (the learned encoder's sampler, deterministic), so a CAD mesh alone has a size, a
height and a shape to compare with a scan's.

Soft bins (Gaussian bumps one bin wide) make the cosine of two scalars' codes a smooth kernel of
their difference. Everything is invariant to a rotation about +z plus any translation: sizes and
shape spreads are sorted or horizontal/vertical, heights are relative to the fragment's floor,
context uses distances. Under a full SO(3) transform (``--transform so3``) the gravity-based
blocks lose their meaning. Words are hashed with CRC32 (stable across processes, unlike ``hash``).

Never feed 3RScan's per-point ``red,green,blue`` here: they are annotation label colours. The
importers do not put them in ``Node.colors``.
"""

from __future__ import annotations

import re
import zlib
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from sgalign_client.fragment import Fragment, Node
from sgalign_client.geometry import node_centroid
from sgalign_server.matching.registration import Registration, RegistrationConfig, crop_tolerances, register_matches
from sgalign_server.matching.similarity import Match, mutual_nearest_neighbours

_STOPWORDS = frozenset(
    "a an the of to in on at is it its this that with and or by for from as be are which there".split()
)
_TOKEN = re.compile(r"[a-z]+")


def _soft_bins(x: float, centres: np.ndarray, width: float) -> np.ndarray:
    code = np.exp(-0.5 * ((x - centres) / width) ** 2)
    return code


def _unit(v: np.ndarray) -> np.ndarray:
    n = float(np.linalg.norm(v))
    return v / n if n > 0 else v


def _hash_words(texts: Sequence[str], dim: int, salt: str = "") -> np.ndarray:
    v = np.zeros(dim, dtype=np.float64)
    for text in texts:
        for w in _TOKEN.findall(text.lower()):
            if w not in _STOPWORDS:
                v[zlib.crc32((salt + w).encode()) % dim] += 1.0
    return v


_LOG_SIZE = np.linspace(np.log(0.02), np.log(8.0), 16)
_HEIGHT = np.linspace(0.0, 3.0, 13)
_CHANNEL = np.linspace(0.0, 255.0, 8)
_SHAPE_RATIO = np.linspace(0.0, 1.0, 6)


@dataclass(frozen=True)
class BaselineWeights:
    """Weight of each descriptor block in the cosine (see the module docstring)."""

    size: float = 1.0
    height: float = 0.7
    colour: float = 0.5
    shape: float = 0.7
    text: float = 1.0
    referrals: float = 0.6
    context: float = 0.6


_BLOCK_DIMS = {"size": 3 * 16, "height": 2 * 13, "colour": 3 * 8, "shape": 3 * 16 + 3 * 6,
               "text": 128, "referrals": 64, "context": 32}


def _rgb_of(node: Node) -> np.ndarray | None:
    value = node.attributes.get("rgb")
    if value:
        try:
            parts = [float(v) for v in value.split(",")]
            if len(parts) == 3:
                return np.asarray(parts)
        except ValueError:
            pass
    if node.colors is not None and len(node.colors):
        return node.colors.astype(np.float64).mean(axis=0)
    return None


def _principal(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Horizontal principal extents (2,) (max first) and the sorted 3D spreads (3,) (std, max first)."""
    p = points.astype(np.float64)
    xy = p[:, :2] - p[:, :2].mean(axis=0)
    _, vecs = np.linalg.eigh(xy.T @ xy + 1e-12 * np.eye(2))
    proj = xy @ vecs
    horiz = np.sort(proj.max(axis=0) - proj.min(axis=0))[::-1]
    centred = p - p.mean(axis=0)
    spreads = np.sqrt(np.clip(np.linalg.eigvalsh(centred.T @ centred / max(len(p), 1)), 0.0, None))[::-1]
    return horiz, spreads


#: Points drawn on a mesh for a node's geometry when it has no point cloud.
MESH_SAMPLES = 512


def _geometry(node: Node) -> np.ndarray | None:
    """The node's points float (N, 3): its point cloud, else samples of its mesh, else None."""
    if node.points is not None and len(node.points):
        return node.points
    if node.mesh is not None:
        from sgalign_server.model.point_encoder import sample_mesh_surface  # numpy only; lazily: it sits beside torch

        return sample_mesh_surface(node.mesh.vertices, node.mesh.faces, MESH_SAMPLES)
    return None


def _z_range(node: Node, geometry: np.ndarray | None) -> tuple[float, float] | None:
    if node.box is not None:
        c, s = node.box.center, node.box.size
        return float(c[2] - s[2] / 2), float(c[2] + s[2] / 2)
    if geometry is not None:
        z = geometry[:, 2]
        return float(z.min()), float(z.max())
    return None


class BaselineEncoder:
    """Hand-made descriptors implementing :class:`sgalign_server.encoding.FragmentEncoder`.

    Args:
        weights: block weights.
        use_label: include the ``label`` hint in the text block (and in neighbours' context).
    """

    name = "baseline"
    version = "baseline-2"  # 2: a mesh alone gives the geometry blocks (baseline-1: label and attributes only)
    dim = sum(_BLOCK_DIMS.values())

    def __init__(self, weights: BaselineWeights = BaselineWeights(), use_label: bool = True):
        self.weights = weights
        self.use_label = use_label

    # -- blocks ---------------------------------------------------------------------------------
    def _size(self, node: Node, geometry: np.ndarray | None) -> np.ndarray | None:
        if node.box is not None:
            sx, sy, sz = (float(v) for v in node.box.size)
            ext = [max(sx, sy), min(sx, sy), sz]
        elif geometry is not None and len(geometry) >= 3:
            horiz, _ = _principal(geometry)
            z = geometry[:, 2]
            ext = [float(horiz[0]), float(horiz[1]), float(z.max() - z.min())]
        else:
            return None
        width = _LOG_SIZE[1] - _LOG_SIZE[0]
        return np.concatenate([_soft_bins(np.log(max(e, 0.02)), _LOG_SIZE, width) for e in ext])

    def _height(self, node: Node, geometry: np.ndarray | None, floor: float | None) -> np.ndarray | None:
        zr = _z_range(node, geometry)
        if zr is None or floor is None:
            return None
        width = _HEIGHT[1] - _HEIGHT[0]
        return np.concatenate([_soft_bins(zr[0] - floor, _HEIGHT, width), _soft_bins(zr[1] - floor, _HEIGHT, width)])

    def _colour(self, node: Node) -> np.ndarray | None:
        rgb = _rgb_of(node)
        if rgb is None:
            return None
        width = _CHANNEL[1] - _CHANNEL[0]
        return np.concatenate([_soft_bins(c, _CHANNEL, width) for c in rgb])

    def _shape(self, geometry: np.ndarray | None) -> np.ndarray | None:
        if geometry is None or len(geometry) < 5:
            return None
        _, spreads = _principal(geometry)
        l1, l2, l3 = (max(float(v), 1e-6) for v in spreads)
        ratios = [(l1 - l2) / l1, (l2 - l3) / l1, l3 / l1]  # linearity, planarity, scattering
        w_size, w_ratio = _LOG_SIZE[1] - _LOG_SIZE[0], _SHAPE_RATIO[1] - _SHAPE_RATIO[0]
        return np.concatenate([*(_soft_bins(np.log(max(2 * v, 0.02)), _LOG_SIZE, w_size) for v in (l1, l2, l3)),
                               *(_soft_bins(r, _SHAPE_RATIO, w_ratio) for r in ratios)])

    def _text(self, node: Node) -> np.ndarray | None:
        texts = ([node.label] if self.use_label and node.label else []) + ([node.caption] if node.caption else [])
        v = _hash_words(texts, _BLOCK_DIMS["text"])
        return v if v.any() else None

    def _referrals(self, node: Node) -> np.ndarray | None:
        v = _hash_words(node.referrals, _BLOCK_DIMS["referrals"], salt="r:")
        return v if v.any() else None

    def _context(self, i: int, names: list[str | None], centres: np.ndarray, has: np.ndarray) -> np.ndarray | None:
        if names[i] is None or not has[i]:
            return None
        d = np.linalg.norm(centres - centres[i], axis=1)
        d[i] = np.inf
        d[~has] = np.inf
        v = np.zeros(_BLOCK_DIMS["context"])
        for j in np.argsort(d, kind="stable")[:4]:
            if np.isfinite(d[j]) and names[j]:
                v[zlib.crc32(("c:" + names[j]).encode()) % len(v)] += float(np.exp(-d[j]))
        return v if v.any() else None

    # -- FragmentEncoder ------------------------------------------------------------------------
    def encode(self, fragment: Fragment) -> np.ndarray:
        """float32 (N, dim), L2-normalised (a node with no usable block gets a zero row)."""
        nodes = fragment.nodes
        geometries = [_geometry(n) for n in nodes]
        zs = [zr[0] for n, g in zip(nodes, geometries) if (zr := _z_range(n, g)) is not None]
        floor = min(zs) if zs else None
        cents = [node_centroid(n) for n in nodes]
        has = np.array([c is not None for c in cents], dtype=bool)
        centres = np.array([c if c is not None else np.zeros(3) for c in cents], dtype=np.float64).reshape(-1, 3)
        names: list[str | None] = []
        for n in nodes:
            words = [w for w in _TOKEN.findall(((n.label if self.use_label else None) or n.caption or "").lower())
                     if w not in _STOPWORDS]
            names.append(" ".join(words[-1:]) or None)  # the head noun, roughly
        w = self.weights
        out = np.zeros((len(nodes), self.dim), dtype=np.float64)
        for i, (n, g) in enumerate(zip(nodes, geometries)):
            blocks = {
                "size": self._size(n, g), "height": self._height(n, g, floor), "colour": self._colour(n),
                "shape": self._shape(g), "text": self._text(n), "referrals": self._referrals(n),
                "context": self._context(i, names, centres, has),
            }
            start = 0
            for key, dim in _BLOCK_DIMS.items():
                b = blocks[key]
                if b is not None:
                    out[i, start:start + dim] = _unit(b) * np.sqrt(getattr(w, key))
                start += dim
            out[i] = _unit(out[i])
        return out.astype(np.float32)

    def encode_many(self, fragments: Sequence[Fragment]) -> list[np.ndarray]:
        return [self.encode(f) for f in fragments]


# -- the geometric check ----------------------------------------------------------------------
@dataclass(frozen=True)
class GeometricCheck:
    """Candidate matches (mutual nearest neighbours) and the subset a rigid transform explains.

    ``verified`` are the candidates that are inliers of ``registration`` (empty when None).
    """

    candidates: tuple[Match, ...]
    verified: tuple[Match, ...]
    registration: Registration | None


def node_positions(fragment: Fragment) -> tuple[np.ndarray, np.ndarray]:
    """float64 (N, 3) node centroids (box centre, else mean point/vertex; NaN when none) and bool (N,) validity."""
    cents = [node_centroid(n) for n in fragment.nodes]
    ok = np.array([c is not None for c in cents], dtype=bool)
    pos = np.array([c if c is not None else np.full(3, np.nan) for c in cents], dtype=np.float64).reshape(-1, 3)
    return pos, ok


def geometric_check(source: Fragment, reference: Fragment, sim: np.ndarray,
                    config: RegistrationConfig = RegistrationConfig(), min_similarity: float = 0.0) -> GeometricCheck:
    """Mutual nearest neighbours of ``sim`` (Ns, Nr), registered by RANSAC (+ ICP on points);
    matches inconsistent with the transform are rejected. Boxes on both sides widen a match's
    tolerance by :func:`~sgalign_server.matching.registration.crop_tolerances`."""
    src_pos, src_ok = node_positions(source)
    ref_pos, ref_ok = node_positions(reference)
    cands = tuple(m for m in mutual_nearest_neighbours(sim, min_similarity)
                  if src_ok[m.source] and ref_ok[m.reference])
    if not cands:
        return GeometricCheck((), (), None)
    pairs = np.array([[m.source, m.reference] for m in cands], dtype=np.int64)
    weights = np.array([max(m.similarity, 1e-3) for m in cands])
    sizes = lambda f, idx: np.array([f.nodes[i].box.size if f.nodes[i].box is not None else np.full(3, np.nan)  # noqa: E731
                                     for i in idx], dtype=np.float64).reshape(-1, 3)
    tolerances = crop_tolerances(sizes(source, pairs[:, 0]), sizes(reference, pairs[:, 1]))
    reg = register_matches(src_pos, ref_pos, pairs, weights=weights, tolerances=tolerances,
                           src_points=[n.points for n in source.nodes], ref_points=[n.points for n in reference.nodes],
                           config=config)
    verified = () if reg is None else tuple(cands[i] for i in reg.inliers)
    return GeometricCheck(cands, verified, reg)

