"""The map frame and the fragments' poses in it (issue 5, "The map frame and poses"; numpy + scipy).

Fragments are the vertices of a pose graph; each verified registration is an edge carrying the
measured ``T_ref_from_src``. Connected components (union-find over the links) are the pieces of
the map that can be put into one frame: each is anchored by its earliest fragment (upload order;
the map's first fragment anchors the map frame, component 0) whose pose is the identity. A
fragment linked to nothing yet forms its own component, joined to another when a later link
connects them.

Initial poses come from a maximum-weight spanning tree (Kruskal by link weight, so the strongest
registrations place each fragment). When a component has more links than a tree, a small pose-graph
optimisation over yaw + translation per fragment (``scipy.optimize.least_squares``, soft-L1 loss
so one bad link cannot drag the others) makes the poses consistent. No pose-graph package: gtsam
has no wheel for this Python here, and a yaw + translation graph of a few hundred fragments is a
few lines over scipy.

After it, the link that disagrees most with the optimised poses (beyond ``loop_translation`` /
``loop_rotation``) is rejected and the poses solved again, until all kept links agree: look-alike
furniture groups can be registered consistently with each other yet not with the rest of the map,
and the merge drops the node matches of rejected links too.

Poses are float64 (4, 4) ``T_map_from_fragment``: ``x_map = T[:3, :3] @ x_fragment + T[:3, 3]``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Mapping, Sequence

import numpy as np
from scipy import sparse
from scipy.optimize import least_squares

from sgalign_client.geometry import invert, yaw_transform


@dataclass(frozen=True)
class PoseLink:
    """A verified registration: ``T_ref_from_src`` float64 (4, 4) maps ``source`` into ``reference``.

    ``weight`` > 0 is how much to trust it (e.g. the verification's evidence)."""

    source: str
    reference: str
    T_ref_from_src: np.ndarray
    weight: float = 1.0


@dataclass(frozen=True)
class PoseConfig:
    """Knobs of :func:`solve_poses`."""

    optimise: bool = True  # run the pose-graph optimisation when a component has a loop
    rotation_sigma: float = math.radians(1.0)  # expected rotation noise of one link (radians)
    translation_sigma: float = 0.05  # expected translation noise of one link (metres)
    max_nfev: int = 15  # least-squares function evaluations per component (warm-started from the tree)
    loop_translation: float = 0.3  # metres: a loop-closing link farther than this from the tree is rejected
    loop_rotation: float = math.radians(5.0)  # radians: likewise for its rotation


@dataclass(frozen=True)
class MapPoses:
    """Every fragment's pose and component.

    ``poses[f]`` is float64 (4, 4) ``T_frame_from_fragment`` where the frame is that of
    ``anchors[components[f]]`` (the map frame for component 0). ``components`` number components by
    their anchor's upload position, so component 0 holds the map's first fragment.
    """

    poses: Mapping[str, np.ndarray]
    components: Mapping[str, int]
    anchors: tuple[str, ...]
    links_used: int = 0
    optimised: tuple[int, ...] = field(default=())  # components whose poses were optimised
    rejected: frozenset[tuple[str, str]] = frozenset()  # (source, reference) of links the loops refused

    def in_map_frame(self, fragment: str) -> bool:
        """The fragment is placed in the map frame (it shares the first fragment's component)."""
        return self.components.get(fragment) == 0


class _UnionFind:
    def __init__(self, items: Sequence[str]):
        self.parent = {x: x for x in items}

    def find(self, x: str) -> str:
        root = x
        while self.parent[root] != root:
            root = self.parent[root]
        while self.parent[x] != root:
            self.parent[x], x = root, self.parent[x]
        return root

    def union(self, a: str, b: str) -> bool:
        ra, rb = self.find(a), self.find(b)
        if ra == rb:
            return False
        self.parent[rb] = ra
        return True


def _yaw_of(T: np.ndarray) -> float:
    return math.atan2(T[1, 0], T[0, 0])


def _wrap(a: np.ndarray | float) -> np.ndarray | float:
    return (np.asarray(a) + math.pi) % (2 * math.pi) - math.pi


def solve_poses(fragments: Sequence[str], links: Sequence[PoseLink], config: PoseConfig = PoseConfig()) -> MapPoses:
    """Poses of ``fragments`` (in upload order) from the verified ``links`` between them.

    After the optimisation the link that disagrees most with the poses, when beyond
    ``loop_translation`` / ``loop_rotation``, is rejected and the poses are solved again without
    it, until every kept link agrees. Links naming a fragment not in ``fragments`` are ignored.
    Deterministic: the result depends only on the order of ``fragments`` and the set of links
    (ties broken by fragment order)."""
    order = {f: i for i, f in enumerate(fragments)}
    if len(order) != len(fragments):
        raise ValueError("fragments: duplicate names")
    kept = sorted((lk for lk in links if lk.source in order and lk.reference in order and lk.source != lk.reference),
                  key=lambda lk: (-lk.weight, min(order[lk.source], order[lk.reference]),
                                  max(order[lk.source], order[lk.reference])))
    rejected: set[tuple[str, str]] = set()
    while True:
        poses, components, anchors, optimised = _solve(list(fragments), order, kept, config)
        if not config.optimise or not optimised:
            break
        worst, worst_excess = None, 1.0
        for lk in kept:
            predicted = invert(poses[lk.reference]) @ poses[lk.source]  # T_ref_from_src the poses imply
            diff = invert(predicted) @ np.asarray(lk.T_ref_from_src, dtype=np.float64)
            excess = max(float(np.linalg.norm(diff[:3, 3])) / config.loop_translation,
                         abs(float(_wrap(_yaw_of(diff)))) / config.loop_rotation)
            if excess > worst_excess:
                worst, worst_excess = lk, excess
        if worst is None:
            break
        rejected.add((worst.source, worst.reference))
        kept = [lk for lk in kept if lk is not worst]
    frozen = {}
    for f in fragments:
        T = poses[f].copy()
        T.setflags(write=False)
        frozen[f] = T
    return MapPoses(frozen, components, anchors, len(kept), tuple(optimised), frozenset(rejected))


def _solve(fragments: list[str], order: Mapping[str, int], usable: list[PoseLink], config: PoseConfig):
    """(poses, components, anchors, optimised components) from links sorted strongest first."""
    uf = _UnionFind(fragments)
    tree: dict[str, list[tuple[str, np.ndarray]]] = {f: [] for f in fragments}  # neighbour, T_neighbour_from_f
    for lk in usable:
        if uf.union(lk.source, lk.reference):
            T = np.asarray(lk.T_ref_from_src, dtype=np.float64)
            tree[lk.source].append((lk.reference, T))
            tree[lk.reference].append((lk.source, invert(T)))
    roots: dict[str, str] = {}  # components by their earliest fragment
    for f in fragments:
        roots.setdefault(uf.find(f), f)
    anchors = tuple(roots[r] for r in sorted(roots, key=lambda r: order[roots[r]]))
    comp_of_anchor = {a: i for i, a in enumerate(anchors)}
    components = {f: comp_of_anchor[roots[uf.find(f)]] for f in fragments}
    poses: dict[str, np.ndarray] = {}
    for anchor in anchors:  # breadth-first over the spanning tree
        poses[anchor] = np.eye(4)
        queue = [anchor]
        while queue:
            f = queue.pop(0)
            for g, T_g_from_f in sorted(tree[f], key=lambda x: order[x[0]]):
                if g not in poses:
                    poses[g] = poses[f] @ invert(T_g_from_f)  # T_map_from_g = T_map_from_f @ T_f_from_g
                    queue.append(g)
    optimised = []
    if config.optimise:
        for c, anchor in enumerate(anchors):
            members = [f for f in fragments if components[f] == c]
            inside = [lk for lk in usable if components[lk.source] == c and components[lk.reference] == c]
            if len(inside) > len(members) - 1 and len(members) > 1:
                poses.update(_optimise(members, anchor, inside, poses, config))
                optimised.append(c)
    return poses, components, anchors, tuple(optimised)


def _optimise(members: list[str], anchor: str, links: list[PoseLink], init: Mapping[str, np.ndarray],
              config: PoseConfig) -> dict[str, np.ndarray]:
    """Least squares over (yaw, tx, ty, tz) of every member but the anchor (held at identity).

    The residual of a link s -> r is T_map_from_r @ T_r_from_s against T_map_from_s: its yaw
    difference over ``rotation_sigma`` and its translation difference over ``translation_sigma``,
    times sqrt(weight). Vectorised, with the Jacobian's sparsity given, so a few hundred
    fragments solve in milliseconds."""
    free = [f for f in members if f != anchor]
    col = {f: i for i, f in enumerate(free)}
    x0 = np.concatenate([[_yaw_of(init[f]), *init[f][:3, 3]] for f in free])
    s_idx = np.array([col.get(lk.source, -1) for lk in links])  # -1: the anchor
    r_idx = np.array([col.get(lk.reference, -1) for lk in links])
    yaw_rs = np.array([_yaw_of(np.asarray(lk.T_ref_from_src)) for lk in links])
    t_rs = np.array([np.asarray(lk.T_ref_from_src)[:3, 3] for lk in links])  # (L, 3)
    w = np.sqrt(np.array([lk.weight for lk in links]))[:, None]  # (L, 1)
    scale = np.array([config.rotation_sigma, *(3 * [config.translation_sigma])])

    def unpack(x: np.ndarray, idx: np.ndarray) -> np.ndarray:
        poses = np.vstack([x.reshape(-1, 4), np.zeros((1, 4))])  # row -1: the anchor at identity
        return poses[idx]  # (L, 4)

    def residuals(x: np.ndarray) -> np.ndarray:
        ps, pr = unpack(x, s_idx), unpack(x, r_idx)
        c, si = np.cos(pr[:, 0]), np.sin(pr[:, 0])
        pred_t = np.stack([c * t_rs[:, 0] - si * t_rs[:, 1], si * t_rs[:, 0] + c * t_rs[:, 1], t_rs[:, 2]], axis=1)
        res = np.concatenate([_wrap(pr[:, :1] + yaw_rs[:, None] - ps[:, :1]), pred_t + pr[:, 1:] - ps[:, 1:]], axis=1)
        return (w * res / scale).reshape(-1)  # (L * 4,)

    L, F = len(links), len(free)
    rows = np.arange(4 * L).reshape(L, 4)

    def jacobian(x: np.ndarray) -> sparse.csr_matrix:
        pr = unpack(x, r_idx)
        c, si = np.cos(pr[:, 0]), np.sin(pr[:, 0])
        d_yaw_r = np.stack([np.ones(L), -si * t_rs[:, 0] - c * t_rs[:, 1], c * t_rs[:, 0] - si * t_rs[:, 1],
                            np.zeros(L)], axis=1)  # (L, 4): d residual / d yaw_r
        r_list, c_list, v_list = [], [], []
        for idx, sign, dyaw in ((r_idx, 1.0, d_yaw_r), (s_idx, -1.0, None)):
            ok = idx >= 0
            for comp in range(4):  # yaw, tx, ty, tz columns of that fragment
                if comp == 0:
                    vals = dyaw if dyaw is not None else np.tile([-1.0, 0.0, 0.0, 0.0], (L, 1))
                    for k in range(4):
                        r_list.append(rows[ok, k]), c_list.append(4 * idx[ok]), v_list.append(vals[ok, k])
                else:
                    r_list.append(rows[ok, comp]), c_list.append(4 * idx[ok] + comp)
                    v_list.append(np.full(int(ok.sum()), sign))
        vals = np.concatenate(v_list)
        rr, cc = np.concatenate(r_list), np.concatenate(c_list)
        vals = vals * (w[:, 0][rr // 4] / scale[rr % 4])
        return sparse.csr_matrix((vals, (rr, cc)), shape=(4 * L, 4 * F))

    small = 4 * F <= 400  # dense steps are exact and cheap here; lsmr keeps large maps fast
    sol = least_squares(residuals, x0, jac=(lambda x: jacobian(x).toarray()) if small else jacobian, loss="soft_l1",
                        f_scale=3.0, max_nfev=config.max_nfev, method="trf", tr_solver="exact" if small else "lsmr",
                        tr_options={} if small else {"atol": 1e-6, "btol": 1e-6, "maxiter": 50})
    x = sol.x.reshape(-1, 4)
    return {f: yaw_transform(float(x[col[f], 0]), x[col[f], 1:]) for f in free}
