"""Merge latency on a large map: 200 fragments (~6,000 nodes) uploaded one by one into one map.

Measures, per fragment, the upload-to-merged time of the merge layer (candidate scoring against
the whole map, pair verification, poses): :meth:`MapState.add` plus the clusters being brought up
to date; and at the end the full unified graph with fused geometry. Wall-clock latencies and the
process's CPU time per upload are both reported (on a shared machine the wall clock includes time
spent waiting for a core). Rooms are generated here (no
real data): 50 rooms of 45 objects, each cut into 4 overlapping windows of 30 objects seen from
their own random frame; the non-learned baseline encoder by default, or ``--model shipped`` (the
shipped SGAligner++ and, as the server, its learned merge verdict; ``--merge-verdict evidence``
for the evidence rules). ``--layout corridor``: one strip of objects instead (a long corridor or
a building floor), cut into ``4 x rooms`` windows of 30 objects, each sharing 25 with the next,
so the whole map is one component whose fragments meet only their neighbours along the strip.
The unified graph is timed twice at the end: as built, and again with the map unchanged.

    .venv/bin/python benchmarks/bench_merge.py [--rooms 50] [--layout rooms|corridor] [--model baseline|shipped]
        [--merge-verdict model|evidence] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from sgalign_client.fragment import Box, Edge, Fragment, Node
from sgalign_client.geometry import transform_fragment, yaw_transform
from sgalign_server.matching.baseline import BaselineEncoder
from sgalign_server.matching.global_map import MapState, MergeConfig

LABELS = ("chair", "table", "sofa", "lamp", "bed", "desk", "shelf", "plant", "cabinet", "monitor", "door", "window",
          "rug", "stool", "bin", "box", "tv", "sink", "toilet", "mirror")


def room(seed: int, n: int = 45) -> list[Node]:
    rng = np.random.default_rng(seed)
    nodes = []
    for i in range(n):
        size = rng.uniform(0.2, 1.6, 3)
        centre = np.array([i * 0.35 + rng.uniform(-0.1, 0.1), rng.uniform(0, 4), size[2] / 2])  # along x
        pts = (centre + (rng.random((48, 3)) - 0.5) * size).astype(np.float32)
        rgb = rng.integers(0, 255, 3)
        label = LABELS[int(rng.integers(len(LABELS)))]
        nodes.append(Node(id=f"o{i}", points=pts, colors=np.tile(rgb, (48, 1)).astype(np.uint8), box=Box(centre, size),
                          caption=f"a {label}", label=label, attributes={"rgb": ",".join(map(str, rgb))}))
    return nodes


def fragments(rooms: int, seed: int = 0, layout: str = "rooms") -> list[tuple[str, Fragment]]:
    rng = np.random.default_rng(seed)
    out = []
    strips = [room(seed * 1000 + r) for r in range(rooms)] if layout == "rooms" else [room(seed * 1000, 20 * rooms + 25)]
    per_strip = 4 if layout == "rooms" else 4 * rooms
    for r, nodes in enumerate(strips):
        for k in range(per_strip):
            part = nodes[k * 5:k * 5 + 30]  # windows of 30 objects, neighbours share 25
            edges = tuple(Edge(part[i].id, part[i + 1].id, "next to") for i in range(len(part) - 1))
            frag = Fragment(nodes=tuple(part), edges=edges, map_id="bench", session=f"robot{k % 4}", key=f"r{r}/{k}")
            T = yaw_transform(float(rng.uniform(0, 2 * np.pi)), rng.uniform(-2, 2, 3) * [1, 1, 0])
            out.append((f"r{r}/{k}", transform_fragment(T, frag)))
    order = rng.permutation(len(out))  # robots of different rooms interleave
    return [out[i] for i in order]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rooms", type=int, default=50)
    ap.add_argument("--layout", default="rooms", choices=("rooms", "corridor"))
    ap.add_argument("--model", default="baseline", choices=("baseline", "shipped"))
    ap.add_argument("--merge-verdict", default="model", choices=("model", "evidence"),
                    help="with --model shipped: its learned merge verdict (as the server) or the evidence rules")
    ap.add_argument("--json")
    args = ap.parse_args()
    frags = fragments(args.rooms, layout=args.layout)
    config = MergeConfig()
    if args.model == "shipped":
        from sgalign_server.model.encoder import load_encoder
        from sgalign_server.service.app import merge_config_of

        enc = load_encoder()
        if args.merge_verdict == "model":
            config = merge_config_of(enc)
    else:
        enc = BaselineEncoder()
    vectors = [enc.encode(f) for _, f in frags]
    state = MapState(config)
    lat, cpu = [], []
    for (name, frag), vec in zip(frags, vectors):
        t0, c0 = time.perf_counter(), time.process_time()
        state.add(name, frag, vec, order_key=name)
        state.clusters()
        lat.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    t0 = time.perf_counter()
    graph = state.unified_graph()
    fuse_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    again = state.unified_graph()
    again_s = time.perf_counter() - t0
    assert len(again.nodes) == len(graph.nodes)
    ms = 1000 * np.asarray(lat)
    result = {
        "fragments": len(frags), "nodes": sum(len(f.nodes) for _, f in frags), "fused_nodes": len(graph.nodes),
        "links": len(state.links), "p50_ms": float(np.median(ms)), "p99_ms": float(np.percentile(ms, 99)),
        "p50_last50_ms": float(np.median(ms[-50:])), "unified_graph_s": fuse_s, "unified_graph_again_s": again_s,
        "layout": args.layout,
        # CPU time of this process per upload: what the merge costs, whatever else the machine runs
        "cpu_p50_ms": float(np.median(1000 * np.asarray(cpu))), "cpu_p99_ms": float(np.percentile(1000 * np.asarray(cpu), 99)),
        "components": len(state.poses().anchors), "model": args.model,
        "merge_verdict": "learned" if config.verify.verdict is not None else "evidence",
    }
    print(json.dumps(result, indent=1))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(result, fh, indent=1)


if __name__ == "__main__":
    main()
