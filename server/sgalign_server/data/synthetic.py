"""Synthetic furnished rooms: seeded, fast, with every modality.

A scene is a rectangular room (floor, four walls, a door, windows) of one of four types
(bedroom, living room, office, dining room), furnished with objects built from primitives
(:mod:`.primitives`) by type-specific rules, then cluttered with small objects on the floor and
on free surfaces. Difficulty is on purpose: several identical instances of one class (chairs
around a table, desks in a row, twin nightstands and lamps), symmetric arrangements (a bed
centred between two nightstands, armchairs either side of a coffee table), similar colours (one
colour per class per scene; wood tones shared across classes) and clutter.

Every object node carries:
- P: a partial noisy point cloud sampled area-uniformly from its visible surfaces (bottoms and
  faces against a wall are never seen), with holes and sliced-off parts (occlusion), Gaussian
  position noise and colour noise; float32 (N, 3) and uint8 (N, 3);
- M: the clean CAD-like mesh (the primitives' union, exact);
- S: its box (centre, size, yaw) and structure edges (support, contact, nearest neighbours);
- T: a caption (size, colour, material, label, sometimes its use); R: referrals.
Edges, captions and referrals come from the same documented derivers (:mod:`.derive`) run on the
exact generated geometry; as they are the synthetic dataset's own modalities, the scene records
them in attribute ``generated`` rather than ``derived``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sgalign_client.fragment import Box, Fragment, Mesh, Node
from sgalign_server.data.derive import derive_captions, derive_referrals, derive_structure_edges
from sgalign_server.data.primitives import CATALOGUE, Part, block, model_mesh

ROOM_TYPES = ("bedroom", "living room", "office", "dining room")
SURFACE_ITEMS = {
    "desk": ("monitor", "lamp", "book", "cup"), "table": ("cup", "book", "plant"), "coffee table": ("cup", "book"),
    "nightstand": ("lamp", "book", "cup"), "cabinet": ("lamp", "box", "plant", "book"), "tv stand": ("tv",),
    "bookshelf": ("box", "book"), "bed": ("pillow",), "sofa": ("pillow",),
}
SURFACE_HEIGHT = {"bed": 0.5, "sofa": 0.42}
FLOOR_CLUTTER = ("box", "trash can", "plant", "basket", "stool", "floor lamp")
SMALL_CLUTTER = ("book", "cup", "box", "lamp", "plant")


@dataclass
class _Obj:
    label: str
    parts: list[Part]
    size: np.ndarray  # (3,) w, d, h
    pos: np.ndarray  # (3,) footprint centre, bottom z
    yaw: float
    against: np.ndarray | None  # (2,) outward normal of the wall it backs onto
    wall: int = -1
    s: float = 0.0  # position along its wall


class _Room:
    """The scene under construction: walls, placed objects and their 3D boxes for collisions."""

    def __init__(self, rng: np.random.Generator):
        self.rng = rng
        self.W, self.D = rng.uniform(3.2, 7.0, size=2)
        self.H = float(rng.uniform(2.4, 3.0))
        # walls: outward normal, centre of the wall surface (xy), length
        self.walls = [(np.array([0.0, 1.0]), np.array([0.0, self.D / 2]), self.W),
                      (np.array([0.0, -1.0]), np.array([0.0, -self.D / 2]), self.W),
                      (np.array([1.0, 0.0]), np.array([self.W / 2, 0.0]), self.D),
                      (np.array([-1.0, 0.0]), np.array([-self.W / 2, 0.0]), self.D)]
        self.objects: list[_Obj] = []
        self.lo: list[np.ndarray] = []
        self.hi: list[np.ndarray] = []
        self.colours: dict[str, tuple[np.ndarray, np.ndarray, str]] = {}

    def size_of(self, label: str, scale: float = 1.0) -> np.ndarray:
        k = CATALOGUE[label]
        return self.rng.uniform(k.size_lo, k.size_hi) * scale

    @staticmethod
    def aabb(size: np.ndarray, pos: np.ndarray, yaw: float, pad: tuple = (0, 0)) -> tuple[np.ndarray, np.ndarray]:
        c, s = abs(math.cos(yaw)), abs(math.sin(yaw))
        w, d = size[0], size[1] + pad[0]
        ex, ey = (c * w + s * d) / 2, (s * w + c * d) / 2
        off = np.array([-math.sin(yaw), math.cos(yaw)]) * (-pad[0] / 2)  # padding grows the front (-y)
        cx, cy = pos[0] + off[0], pos[1] + off[1]
        return np.array([cx - ex, cy - ey, pos[2]]), np.array([cx + ex, cy + ey, pos[2] + size[2]])

    def free(self, lo: np.ndarray, hi: np.ndarray, ignore: int = -1) -> bool:
        m = 0.5 * 1e-3
        inside = (lo[:2] >= [-self.W / 2 - 0.2, -self.D / 2 - 0.2]).all() and (hi[:2] <= [self.W / 2 + 0.2, self.D / 2 + 0.2]).all()
        if not inside:
            return False
        if not self.lo:
            return True
        L, Hh = np.array(self.lo), np.array(self.hi)
        hit = ((lo < Hh - m) & (hi > L + m)).all(axis=1)
        if 0 <= ignore < len(hit):
            hit[ignore] = False
        return not hit.any()

    def add(self, label: str, size: np.ndarray, pos: np.ndarray, yaw: float, against=None, wall=-1, s=0.0,
            pad=(0, 0), ignore: int = -1, parts=None) -> int | None:
        lo, hi = self.aabb(size, pos, yaw, pad)
        if not self.free(lo, hi, ignore):
            return None
        parts = parts if parts is not None else CATALOGUE[label].build(*size)
        self.objects.append(_Obj(label, parts, size, pos, yaw, against, wall, s))
        self.lo.append(lo)
        self.hi.append(hi)
        return len(self.objects) - 1

    # -- placement rules ------------------------------------------------------------------------
    def against_wall(self, label: str, wall: int | None = None, s: float | None = None, z: float = 0.0,
                     size=None, gap: float | None = None, pad=(0.0, 0.0), tries: int = 12) -> int | None:
        size = self.size_of(label) if size is None else size
        for _ in range(tries):
            w = int(self.rng.integers(4)) if wall is None else wall
            n, centre, length = self.walls[w]
            if size[0] > length - 0.1:
                continue
            half = (length - size[0]) / 2 - 0.05
            si = float(self.rng.uniform(-half, half)) if s is None else float(np.clip(s, -half, half))
            tangent = np.array([n[1], -n[0]])
            g = float(self.rng.uniform(0.0, 0.04)) if gap is None else gap
            xy = centre + tangent * si - n * (size[1] / 2 + g)
            yaw = math.atan2(-n[0], n[1])  # the object's +y (its back) points into the wall
            i = self.add(label, size, np.array([xy[0], xy[1], z]), yaw, against=n, wall=w, s=si, pad=pad)
            if i is not None:
                return i
        return None

    def beside(self, anchor: int, label: str, side: int, size=None) -> int | None:
        a = self.objects[anchor]
        size = self.size_of(label) if size is None else size
        s = a.s + side * (a.size[0] / 2 + size[0] / 2 + 0.04)
        return self.against_wall(label, wall=a.wall, s=s, size=size, gap=0.02, tries=1)

    def in_front(self, anchor: int, label: str, distance: float, facing: bool = True, size=None) -> int | None:
        """``label`` in front of ``anchor`` (its -y side), facing it (its back away) or the same way."""
        a = self.objects[anchor]
        size = self.size_of(label) if size is None else size
        fwd = np.array([math.sin(a.yaw), -math.cos(a.yaw)])  # the anchor's front, -y rotated
        xy = a.pos[:2] + fwd * (a.size[1] / 2 + distance + size[1] / 2)
        yaw = a.yaw + math.pi if facing else a.yaw
        return self.add(label, size, np.array([xy[0], xy[1], 0.0]), yaw)

    def on_top(self, support: int, label: str, x: float | None = None, tries: int = 6) -> int | None:
        sup = self.objects[support]
        top = SURFACE_HEIGHT.get(sup.label, float(sup.size[2]))
        for _ in range(tries):
            size = self.size_of(label)
            if label == "plant":
                size = size * np.array([0.6, 0.6, 0.4])
            size[:2] = np.minimum(size[:2], sup.size[:2] * 0.8)
            free = (sup.size[:2] - size[:2]) / 2
            lx = float(self.rng.uniform(-free[0], free[0])) if x is None else x * free[0]
            ly = float(self.rng.uniform(-free[1], free[1]))
            if sup.label in ("bed", "sofa"):  # pillows at the head / back
                ly = free[1] * float(self.rng.uniform(0.5, 1.0))
            c, s = math.cos(sup.yaw), math.sin(sup.yaw)
            xy = sup.pos[:2] + np.array([c * lx - s * ly, s * lx + c * ly])
            yaw = sup.yaw + (math.pi if label in ("monitor", "tv") else float(self.rng.choice([0.0, 0.5 * math.pi])) * (label not in ("pillow",)))
            i = self.add(label, size, np.array([xy[0], xy[1], top]), yaw, ignore=support)
            if i is not None:
                return i
        return None

    def on_wall(self, label: str, z: float, wall: int | None = None, s: float | None = None) -> int | None:
        size = self.size_of(label)
        return self.against_wall(label, wall=wall, s=s, z=z, size=size, gap=-size[1] / 2 if label == "window" else 0.0,
                                 pad=(0.8, 0.0) if label == "door" else (0.0, 0.0))

    def free_spot(self, label: str, tries: int = 10) -> int | None:
        for _ in range(tries):
            size = self.size_of(label)
            xy = self.rng.uniform([-self.W / 2 + 0.3, -self.D / 2 + 0.3], [self.W / 2 - 0.3, self.D / 2 - 0.3])
            yaw = float(self.rng.uniform(0, 2 * math.pi)) if self.rng.random() < 0.5 else float(self.rng.integers(4)) * math.pi / 2
            i = self.add(label, size, np.array([xy[0], xy[1], 0.0]), yaw)
            if i is not None:
                return i
        return None


def _chairs_around(room: _Room, table: int, n: int, label: str = "chair") -> None:
    t = room.objects[table]
    size = room.size_of(label)  # identical chairs
    per_side = [n // 2 + n % 2, n // 2]
    for side, m in zip((-1, 1), per_side):
        for k in range(m):
            lx = ((k + 0.5) / m - 0.5) * t.size[0]
            ly = side * (t.size[1] / 2 + size[1] / 2 + 0.03)
            c, s = math.cos(t.yaw), math.sin(t.yaw)
            xy = t.pos[:2] + np.array([c * lx - s * ly, s * lx + c * ly])
            yaw = t.yaw + (0.0 if side > 0 else math.pi)  # the chair's back away from the table
            room.add(label, size, np.array([xy[0], xy[1], 0.0]), yaw)


def _furnish(room: _Room, kind: str) -> None:
    rng = room.rng
    centred = rng.random() < 0.6
    if kind == "bedroom":
        bed = room.against_wall("bed", s=0.0 if centred else None, gap=0.01)
        if bed is not None:
            ns = room.size_of("nightstand")
            lamp_size = room.size_of("lamp")
            for side in ((-1, 1) if rng.random() < 0.8 else (int(rng.choice([-1, 1])),)):
                n = room.beside(bed, "nightstand", side, size=ns.copy())
                if n is not None and rng.random() < 0.8:
                    room.add("lamp", lamp_size.copy(), np.array([*room.objects[n].pos[:2], ns[2]]), room.objects[n].yaw, ignore=n)
            for x in (-0.6, 0.6)[: int(rng.integers(1, 3))]:
                room.on_top(bed, "pillow", x=x)
            b = room.objects[bed]
            room.on_wall("picture", z=float(rng.uniform(1.3, 1.6)), wall=b.wall, s=b.s)
        room.against_wall("wardrobe")
        if rng.random() < 0.5:
            d = room.against_wall("desk")
            if d is not None:
                room.in_front(d, "chair", 0.02)
                room.on_top(d, str(rng.choice(["lamp", "monitor"])))
    elif kind == "living room":
        sofa = room.against_wall("sofa", s=0.0 if centred else None)
        if sofa is not None:
            ct = room.in_front(sofa, "coffee table", float(rng.uniform(0.35, 0.6)), facing=False)
            if ct is not None:
                size = room.size_of("armchair")
                t = room.objects[ct]
                for side in (-1, 1):
                    lx = side * (t.size[0] / 2 + size[1] / 2 + 0.3)
                    c, s = math.cos(t.yaw), math.sin(t.yaw)
                    xy = t.pos[:2] + np.array([c * lx, s * lx])
                    room.add("armchair", size.copy(), np.array([xy[0], xy[1], 0.0]), t.yaw + side * math.pi / 2)
                room.on_top(ct, "cup")
            for _ in range(int(rng.integers(1, 4))):
                room.on_top(sofa, "pillow")
            s_ = room.objects[sofa]
            tv = room.against_wall("tv stand", wall=s_.wall ^ 1, s=0.0 if centred else None)
            if tv is not None:
                room.on_top(tv, "tv", x=0.0)
                shelf = room.size_of("bookshelf")
                for side in (-1, 1):
                    room.beside(tv, "bookshelf", side, size=shelf.copy())
        room.against_wall("floor lamp")
        room.free_spot("plant")
    elif kind == "office":
        desk = room.size_of("desk")
        chair = room.size_of("chair")
        monitor = room.size_of("monitor")
        wall = int(rng.integers(4))
        for k in range(int(rng.integers(2, 5))):
            d = room.against_wall("desk", wall=wall if k < 2 else None, size=desk.copy())
            if d is None:
                continue
            room.in_front(d, "chair", 0.02, size=chair.copy())
            o = room.objects[d]
            room.add("monitor", monitor.copy(), np.array([*o.pos[:2], desk[2]]), o.yaw + math.pi, ignore=d)
        room.against_wall("bookshelf")
        room.against_wall("cabinet")
        room.free_spot("trash can")
    else:  # dining room
        size = room.size_of("table")
        xy = rng.uniform(-0.3, 0.3, size=2) * (0.0 if centred else 1.0)
        t = room.add("table", size, np.array([xy[0], xy[1], 0.0]), float(rng.integers(2)) * math.pi / 2)
        if t is not None:
            _chairs_around(room, t, int(rng.integers(4, 7)))
            room.on_top(t, "cup")
        for _ in range(int(rng.integers(1, 3))):
            c = room.against_wall("cabinet")
            if c is not None and rng.random() < 0.6:
                room.on_top(c, str(rng.choice(["lamp", "plant", "box"])))
        room.on_wall("picture", z=float(rng.uniform(1.3, 1.6)))


def _mirror(room: _Room, target: int) -> None:
    """Make the room (nearly) mirror-symmetric about x = 0: every object on the x > 0 side is
    dropped and replaced by the mirror image of the x < 0 side, where it fits. Symmetric rooms
    are what makes registration ambiguous in real buildings (twin desks, twin beds)."""
    keep = [i for i, o in enumerate(room.objects) if o.pos[0] <= 0.05 or o.label in ("door", "window")]
    objs = [room.objects[i] for i in keep]
    room.objects, room.lo, room.hi = objs, [room.lo[i] for i in keep], [room.hi[i] for i in keep]
    for o in list(objs):
        if o.pos[0] > -0.05 or o.label in ("door", "window") or len(room.objects) >= target:
            continue
        against = None if o.against is None else np.array([-o.against[0], o.against[1]])
        wall = {2: 3, 3: 2}.get(o.wall, o.wall)
        # the exact mirror image: M R(yaw) = R(-yaw) M with M = diag(-1, 1, 1), so each part's local
        # x flips and the yaw changes sign
        parts = [Part((-p.centre[0], p.centre[1], p.centre[2]), p.size, p.cylinder, p.role) for p in o.parts]
        room.add(o.label, o.size, np.array([-o.pos[0], o.pos[1], o.pos[2]]), -o.yaw, against=against,
                 wall=wall, s=-o.s if wall in (0, 1) else o.s, parts=parts)


def _clutter(room: _Room, target: int) -> None:
    rng = room.rng
    for _ in range(4 * target):
        if len(room.objects) >= target:
            return
        supports = [i for i, o in enumerate(room.objects) if o.label in SURFACE_ITEMS and o.label not in ("bed", "sofa", "tv stand")]
        if supports and rng.random() < 0.5:
            sup = int(rng.choice(supports))
            room.on_top(sup, str(rng.choice(SURFACE_ITEMS[room.objects[sup].label] + SMALL_CLUTTER[:2])))
        else:
            room.free_spot(str(rng.choice(FLOOR_CLUTTER)))


def _structure(room: _Room) -> None:
    """The floor and the four walls, as objects (they are in real scans too)."""
    floor = block(room.W, room.D, 0.05)
    room.objects.append(_Obj("floor", floor, np.array([room.W, room.D, 0.05]), np.array([0.0, 0.0, -0.05]), 0.0, None))
    for w, (n, centre, length) in enumerate(room.walls):
        size = np.array([length + 0.2, 0.1, room.H])
        xy = centre + n * 0.05
        room.objects.append(_Obj("wall", block(*size), size, np.array([xy[0], xy[1], 0.0]), math.atan2(-n[0], n[1]), n, w))


def _colour_of(room: _Room, label: str) -> tuple[np.ndarray, np.ndarray, str]:
    """One colour and material per class per scene (identical chairs look identical)."""
    if label not in room.colours:
        k = CATALOGUE.get(label)
        if k is None:  # floor, wall
            grey = room.rng.uniform(150, 235)
            main = np.array([grey, grey * 0.97, grey * 0.92])
            room.colours[label] = (main, main * 0.8, "painted" if label == "wall" else "tiled")
        else:
            main = np.array(k.colours[int(room.rng.integers(len(k.colours)))], dtype=np.float64)
            second = main * room.rng.uniform(0.5, 0.85) if room.rng.random() < 0.7 else np.full(3, room.rng.uniform(30, 200))
            room.colours[label] = (main, second, k.materials[int(room.rng.integers(len(k.materials)))])
    main, second, material = room.colours[label]
    jitter = room.rng.normal(0.0, 5.0, size=3)
    return np.clip(main + jitter, 0, 255), np.clip(second + jitter, 0, 255), material


def generate_scene(seed: int, *, n_objects: tuple[int, int] = (12, 30), room_type: str | None = None,
                   referrals_per_node: int = 3, p_symmetric: float = 0.25) -> Fragment:
    """One furnished room with every modality on every object (see the module docstring).

    ``n_objects`` bounds the number of objects including the floor and four walls (the room may
    hold fewer when it is full). With probability ``p_symmetric`` the furniture is mirrored about
    the room's centre line before the clutter goes in (attribute ``symmetric`` = "1"). Deterministic for ``seed``; ``attributes["scan_id"]`` is
    ``f"synthetic-{seed}"``.
    """
    rng = np.random.default_rng(seed)
    room = _Room(rng)
    kind = room_type or str(rng.choice(ROOM_TYPES))
    if kind not in ROOM_TYPES:
        raise ValueError(f"room_type: unknown {kind!r}; choose from {', '.join(ROOM_TYPES)}")
    target = int(rng.integers(n_objects[0], n_objects[1] + 1)) - 5
    room.on_wall("door", z=0.0)
    for _ in range(int(rng.integers(1, 3))):
        room.on_wall("window", z=float(rng.uniform(0.8, 1.1)))
    _furnish(room, kind)
    symmetric = bool(rng.random() < p_symmetric)
    if symmetric:
        _mirror(room, target)
    _clutter(room, target)
    room.objects = room.objects[:max(target, 1)]
    _structure(room)
    tris, face_cols, walls, meshes = [], [], [], []
    for o in room.objects:
        verts, faces, roles = model_mesh(o.parts)
        c, s = math.cos(o.yaw), math.sin(o.yaw)
        world = verts @ np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]]) + o.pos
        main, second, material = _colour_of(room, o.label)
        meshes.append((world, faces, main, material))
        tris.append(world[faces])
        face_cols.append(np.where(roles[:, None] == 0, main, second))
        walls.append(o.against)
    from sgalign_server.data.scan_simulation import simulate_scan

    clouds = simulate_scan(tris, face_cols, walls, rng)
    nodes = []
    for i, (o, (world, faces, main, material), (pts, cols)) in enumerate(zip(room.objects, meshes, clouds)):
        verts_local = np.array([[p.centre[k] + sgn * p.size[k] / 2 for k in range(3)] for p in o.parts for sgn in (-1, 1)])
        lo, hi = verts_local.min(axis=0), verts_local.max(axis=0)
        mid = (lo + hi) / 2
        c, s = math.cos(o.yaw), math.sin(o.yaw)
        centre = o.pos + np.array([c * mid[0] - s * mid[1], s * mid[0] + c * mid[1], mid[2]])
        attrs = {"rgb": ",".join(str(int(round(v))) for v in main), "material": material}
        if o.label in CATALOGUE and CATALOGUE[o.label].affordance:
            attrs["affordance"] = CATALOGUE[o.label].affordance
        nodes.append(Node(id=str(i + 1), points=pts, colors=cols, mesh=Mesh(vertices=world.astype(np.float32), faces=faces),
                          box=Box(center=centre, size=hi - lo, yaw=o.yaw), label=o.label, attributes=attrs))
    sid = f"synthetic-{seed}"
    frag = Fragment(nodes=tuple(nodes), frame=sid, attributes={"scan_id": sid, "dataset": "synthetic", "scene_type": kind,
                                                               "symmetric": "1" if symmetric else "0"})
    frag = derive_structure_edges(frag)
    frag = derive_captions(frag, rng)
    frag = derive_referrals(frag, rng, per_node=referrals_per_node)
    attrs = dict(frag.attributes)
    attrs.pop("derived", None)
    attrs["generated"] = "M,P,R,S,T"
    return frag.replace(attributes=attrs)


def scene_seeds(n: int, seed: int) -> list[int]:
    """The per-scene seeds of :func:`generate_scenes`: scene i uses ``seed * 100_003 + i``."""
    return [seed * 100_003 + i for i in range(n)]


def _generate_one(args: tuple[int, dict]) -> Fragment:
    return generate_scene(args[0], **args[1])


def generate_scenes(n: int, seed: int, *, workers: int = 1, **kwargs) -> list[Fragment]:
    """``n`` scenes with seeds from :func:`scene_seeds`; ``workers`` > 1 generates them in that
    many processes (same scenes, same order)."""
    seeds = scene_seeds(n, seed)
    if workers <= 1 or n < 2:
        return [generate_scene(s, **kwargs) for s in seeds]
    import multiprocessing

    # fork where the platform has it: it does not re-run the caller's main module (spawn would,
    # in a script without a __main__ guard) and starts in milliseconds
    method = "fork" if "fork" in multiprocessing.get_all_start_methods() else "spawn"
    with multiprocessing.get_context(method).Pool(workers) as pool:
        return pool.map(_generate_one, [(s, kwargs) for s in seeds], chunksize=max(1, n // (4 * workers)))
