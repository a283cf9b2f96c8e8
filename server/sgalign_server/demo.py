"""`make demo`: an embedded map server and three robots mapping one room, end to end.

It starts a real gRPC server on a free loopback port with a SQLite store in a temporary data
directory, generates a furnished room and cuts it into three overlapping fragments, each in its
robot's own random frame, plus one fragment of a different room (robot4). The robots upload through the
typed client (each upload's overlap summary checked against the ground truth the generator
knows); then overlap queries, node matches and alignments, each checked the same way, and the
map's unified graph; a top-down picture of the registered fragments is written. The data
directory is removed at the end.

    python -m sgalign_server.demo [--out DIR] [--seed S] [--model baseline|PATH]
"""

from __future__ import annotations

import argparse
import logging
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from sgalign_client.client import MapClient
from sgalign_client.fragment import Fragment
from sgalign_client.geometry import apply, invert, node_centroid, rotation_error_deg
from sgalign_server.data.scenarios import cut_scenario
from sgalign_server.data.synthetic import generate_scene
from sgalign_server.service.app import create_server
from sgalign_server.service.settings import Settings


def _matrix(transform) -> np.ndarray:  # noqa: ANN001 - a pb.Transform
    return np.asarray(transform.matrix, dtype=np.float64).reshape(4, 4)


def draw(fragments: list[Fragment], poses: list[np.ndarray | None], path: Path, title: str) -> None:
    """Top-down picture: each fragment's points and boxes mapped by its estimated pose."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 8), dpi=110)
    colours = plt.get_cmap("tab10")
    for i, (frag, T) in enumerate(zip(fragments, poses)):
        if T is None:
            continue
        c = colours(i)
        for node in frag.nodes:
            if node.points is not None:
                pts = apply(T, node.points)
                ax.scatter(pts[::4, 0], pts[::4, 1], s=0.3, color=c, alpha=0.35)
            if node.box is not None:
                corners = apply(T, node.box.corners())[[0, 2, 6, 4, 0]]
                ax.plot(corners[:, 0], corners[:, 1], color=c, lw=0.8)
        ax.plot([], [], color=c, lw=3, label=f"{frag.session} ({len(frag.nodes)} objects)")
    ax.set_aspect("equal")
    ax.set_xlabel("x (m, robot1's frame)")
    ax.set_ylabel("y (m)")
    ax.set_title(title)
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def run(out: Path, seed: int, model: str) -> int:
    rng = np.random.default_rng(seed)
    room = generate_scene(seed)
    other_room = generate_scene(seed + 1000)
    scenario = cut_scenario(room, 3, rng)
    stranger = cut_scenario(other_room, 2, rng, sessions=("robot4", "robot5")).fragments[0]
    frags = list(scenario.fragments)

    scratch = tempfile.TemporaryDirectory(prefix="sgalign-demo-")  # removed at the end
    data_dir = Path(scratch.name)
    settings = Settings(data_dir=data_dir, host="127.0.0.1", port=0, model=model)
    t0 = time.perf_counter()
    server, port = create_server(settings)
    server.start()
    print(f"server: 127.0.0.1:{port}, SQLite store in {data_dir}, started in {time.perf_counter() - t0:.1f} s")
    failures = 0
    try:
        with MapClient(f"127.0.0.1:{port}", timeout=60) as client:
            ids: dict[str, str] = {}
            uploaded: dict[str, Fragment] = {}
            for frag in frags + [stranger]:
                t = time.perf_counter()
                reply = client.upload(frag, map_id="lab")
                ids[frag.key] = reply.fragment.fragment_id
                uploaded[reply.fragment.fragment_id] = frag
                for r in reply.overlaps:  # the truth: two slabs of one room side by side overlap (the
                    other = uploaded[r.fragment_id]  # floor and long walls reach into slabs further off too)
                    shares = (frag is not stranger and other is not stranger
                              and abs(frags.index(frag) - frags.index(other)) == 1)
                    if r.overlaps != shares:
                        failures += 1
                        print(f"  WRONG: {frag.session} -> {other.session} overlaps={r.overlaps} (truth {shares})")
                # The verdict (verified geometry), not the alignment score alone, says what overlaps:
                # look-alike furniture can give an unrelated fragment the higher score.
                hits = [f"{r.session}/{r.fragment_id} (score {r.alignment_score:.2f})" for r in reply.overlaps if r.overlaps]
                best = max(reply.overlaps, key=lambda r: r.alignment_score, default=None)
                summary = ("first fragment of the map" if best is None else f"overlaps {', '.join(hits)}" if hits
                           else f"no overlap (highest score {best.session}/{best.fragment_id}, {best.alignment_score:.2f})")
                print(f"upload {frag.session:8s} {len(frag.nodes):3d} nodes in {1000 * (time.perf_counter() - t):6.1f} ms; {summary}")

            # Overlap: robot2's fragment against the stored map.
            res = client.overlap(ids[frags[1].key], map_id="lab")
            print("\noverlap of robot2's fragment with the stored fragments:")
            truth = {ids[f.key]: bool(set(f.node_ids) & set(frags[1].node_ids)) for f in frags}
            truth[ids[stranger.key]] = False  # another room
            for r in res.results:
                if r.fragment_id == ids[frags[1].key]:
                    continue
                ok = r.overlaps == truth[r.fragment_id]
                failures += not ok
                print(f"  {r.session:8s} score {r.alignment_score:.2f}, {r.mutual_matches:2d} mutual matches, "
                      f"overlaps={r.overlaps} (truth {truth[r.fragment_id]}) {'ok' if ok else 'WRONG'}")

            # Matches: robot3's nodes against robot2's fragment; the truth is the shared object id.
            shared = set(frags[2].node_ids) & set(frags[1].node_ids)
            res = client.match(frags[2], map_id="lab", fragment_ids=[ids[frags[1].key]], top_k=1)
            hits = sum(1 for q in res.nodes if q.node_key in shared and q.matches and q.matches[0].node_key == q.node_key)
            print(f"\nmatch robot3 -> robot2: top-1 correct for {hits}/{len(shared)} shared objects")
            failures += hits < 0.8 * len(shared)

            # Register each robot to the previous one (neighbours share objects) and chain the
            # transforms into robot1's frame; compare with the generator's true poses.
            poses: list[np.ndarray | None] = [np.eye(4)]
            T_true_1 = scenario.T_scan_from_fragment[0]
            for i in (1, 2):
                a = client.align(ids[frags[i].key], ids[frags[i - 1].key])
                T = None
                if a.HasField("registration") and poses[i - 1] is not None:
                    T = poses[i - 1] @ _matrix(a.registration.transform)
                poses.append(T)
                if T is None:
                    print(f"align {frags[i].session} -> {frags[i - 1].session}: not registered")
                    failures += 1
                    continue
                T_true = invert(T_true_1) @ scenario.T_scan_from_fragment[i]
                rre = rotation_error_deg(T[:3, :3], T_true[:3, :3])
                c = np.array([node_centroid(n) for n in frags[i].nodes])
                rte = float(np.median(np.linalg.norm(apply(T, c) - apply(T_true, c), axis=1)))
                print(f"align {frags[i].session} -> {frags[i - 1].session} ({a.registration.inliers} inliers): "
                      f"pose in robot1's frame off by {rre:.2f} deg, {rte:.3f} m (median over its objects)")
                failures += rre > 5 or rte > 0.2

            graph = client.unified_graph("lab")
            print(f"\nunified graph of map 'lab': {len(graph.nodes)} nodes, {len(graph.edges)} edges "
                  f"({'merged' if graph.merged else 'unmerged: one node per stored object'})")
            from sgalign_client.commands.graph import save_picture

            out.mkdir(parents=True, exist_ok=True)
            save_picture(client, "lab", "png", out / "unified_map.png")
            print(f"unified map picture: {out / 'unified_map.png'}")
            maps = client.list_maps()
            print("maps:", ", ".join(f"{m.map_id} ({m.num_fragments} fragments, {m.num_nodes} nodes)" for m in maps))
    finally:
        server.stop(grace=2)
        scratch.cleanup()
    out.mkdir(parents=True, exist_ok=True)
    picture = out / "map.png"
    draw(frags, poses, picture, "Three robots' fragments registered by sgalign into robot1's frame")
    print(f"\npicture: {picture}")
    print("demo " + ("passed: every answer matched the ground truth" if failures == 0 else f"found {failures} wrong answers"))
    return 0 if failures == 0 else 1


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("demo-output"), help="where the picture goes (default %(default)s)")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--model", default="", help="'baseline', a checkpoint, or empty for the shipped model")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    return run(args.out, args.seed, args.model)


if __name__ == "__main__":
    sys.exit(main())
