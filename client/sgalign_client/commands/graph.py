"""`sgalign graph --map M --format json|spark-dsg|ply|png --out FILE`: export a map's unified graph."""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from sgalign_client.commands.connection import connect, positive_int

FORMATS = ("json", "spark-dsg", "ply", "png")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("graph", help="export a map's unified graph", description=(
        "Export a map's unified graph: objects merged across fragments. json has every node, each with "
        "its pose component (0: the map frame; others are not yet registered to it, each in its own frame); "
        "spark-dsg, ply and png have component 0 only. "
        "spark-dsg writes the spark_dsg JSON that DynamicSceneGraph.load reads (nodes with a box only); "
        "ply the fused points coloured by object; png a top-down picture (fused points, object boxes "
        "coloured by cluster, edges, each session's fragment outlines; needs matplotlib)."))
    p.add_argument("--map", required=True, dest="map_id")
    p.add_argument("--format", choices=FORMATS, default="json", help="output format (default %(default)s)")
    p.add_argument("--out", type=Path, required=True,
                   help="output file ('-' for stdout, except spark-dsg, which needs a .json file name)")
    p.add_argument("--page-size", type=positive_int, default=1000, help="nodes per streamed page (default %(default)s)")
    p.set_defaults(func=run, usage_error=p.error)


def run(args: argparse.Namespace) -> int:
    from sgalign_client.commands.output import message_to_dict

    stdout = str(args.out) == "-"
    if stdout and args.format == "spark-dsg":
        args.usage_error("argument --out: spark-dsg needs a .json file name, not '-' (stdout)")
    if args.format in ("ply", "png"):
        with connect(args) as client:
            n, points, other = save_picture(client, args.map_id, args.format, sys.stdout.buffer if stdout else args.out,
                                            page_size=args.page_size)
        if stdout:
            sys.stdout.buffer.flush()
        wrote = f"{points} points ({n} nodes)" if args.format == "ply" else f"{n} nodes"
        print(f"wrote {wrote} of map {args.map_id!r} to {'stdout' if stdout else args.out}{_left_out(other)}",
              file=sys.stderr if stdout else sys.stdout)
        return 0
    with connect(args) as client:
        graph = client.unified_graph(args.map_id, page_size=args.page_size)
    if args.format == "spark-dsg":
        fragment, skipped, other = graph_fragment(graph)
        from sgalign_client.io.spark_dsg import export_spark_dsg

        export_spark_dsg(fragment, args.out)
        print(f"wrote {len(fragment.nodes)} nodes and {len(fragment.edges)} edges of map {graph.map_id!r} to "
              f"{args.out} ({skipped} nodes without a box left out){_left_out(other)}")
        return 0
    doc = {
        "map_id": graph.map_id, "merged": graph.merged,
        "nodes": [message_to_dict(n) for n in graph.nodes], "edges": [message_to_dict(e) for e in graph.edges],
        "poses": [message_to_dict(p) for p in graph.poses],
    }
    text = json.dumps(doc, indent=1)
    if str(args.out) == "-":
        print(text)
    else:
        tmp = args.out.with_name(args.out.name + ".tmp")
        tmp.write_text(text + "\n")
        os.replace(tmp, args.out)
        print(f"wrote {len(graph.nodes)} nodes and {len(graph.edges)} edges of map {graph.map_id!r} to {args.out}")
    return 0


def _left_out(other: int) -> str:
    return f"; {other} nodes of other components left out (not yet registered to the map frame)" if other else ""


def graph_fragment(graph):  # noqa: ANN001, ANN201 - UnifiedGraph -> (Fragment, int, int)
    """The map frame's part of the unified graph (component 0) as a Fragment (node id = cluster id)
    of the fused nodes that have a box; how many of its nodes had no box; how many nodes of other
    components were left out."""
    from sgalign_client.fragment import Box, Edge, Fragment, Limits, Node

    nodes, in_map = [], [n for n in graph.nodes if n.component == 0]
    for n in in_map:
        if not n.HasField("box"):
            continue
        nodes.append(Node(id=str(n.cluster_id), box=Box(center=list(n.box.center), size=list(n.box.size), yaw=n.box.yaw),
                          label=n.label if n.HasField("label") else None,
                          caption=n.caption if n.HasField("caption") and n.caption else None))
    kept = {node.id for node in nodes}
    edges = tuple(Edge(str(e.source), str(e.target), r) for e in graph.edges for r in e.relations
                  if str(e.source) in kept and str(e.target) in kept and e.source != e.target)
    whole_map = Limits(max_nodes=10_000_000, max_edges=100_000_000)  # a map, not one robot's fragment
    fragment = Fragment(nodes=tuple(nodes), edges=edges, map_id=graph.map_id, frame=f"{graph.map_id}/map",
                        limits=whole_map)
    return fragment, len(in_map) - len(nodes), len(graph.nodes) - len(in_map)


def save_picture(client, map_id: str, fmt: str, path, page_size: int = 1000) -> tuple[int, int, int]:  # noqa: ANN001
    """Write the map frame's part (component 0) of map ``map_id``'s unified graph as ``fmt`` ("ply" or
    "png") to ``path`` (a file name or binary stream); returns (nodes written, points written, nodes
    of other components left out)."""
    from sgalign_client import map_picture

    graph = client.unified_graph(map_id, page_size=page_size, include_points=True)
    nodes = [_map_node(n) for n in graph.nodes if n.component == 0]
    if fmt == "ply":
        map_picture.write_ply(nodes, path)
    else:
        edges = [map_picture.MapEdge(e.source, e.target) for e in graph.edges]
        map_picture.write_png(nodes, edges, path, outlines=_outlines(client, graph), title=(
            f"map {map_id}: {len(nodes)} objects, {sum(n.members > 1 for n in nodes)} merged across fragments"))
    points = sum(len(n.points) for n in nodes if n.points is not None)
    return len(nodes), points, len(graph.nodes) - len(nodes)


def _map_node(n):  # noqa: ANN001, ANN202 - pb.FusedNode -> map_picture.MapNode
    import numpy as np

    from sgalign_client.fragment import Box
    from sgalign_client.map_picture import MapNode

    box = Box(center=list(n.box.center), size=list(n.box.size), yaw=n.box.yaw) if n.HasField("box") else None
    points = colors = None
    if n.HasField("points") and n.points.num_points:
        points = np.frombuffer(n.points.xyz, dtype="<f4").reshape(-1, 3)
        if n.points.rgb:
            colors = np.frombuffer(n.points.rgb, dtype=np.uint8).reshape(-1, 3)
    return MapNode(int(n.cluster_id), n.label if n.HasField("label") else None, box, len(n.members),
                   int(n.component), points, colors)


def _outlines(client, graph):  # noqa: ANN001, ANN202 - per session, fragment footprints in the map frame
    import numpy as np

    from sgalign_client.geometry import apply
    from sgalign_client.map_picture import footprint

    out: dict[str, list] = {}
    for pose in graph.poses:
        if not pose.in_map_frame:
            continue
        _, fragment, _ = client.get_fragment(pose.fragment_id)
        T = np.asarray(pose.transform.matrix, dtype=np.float64).reshape(4, 4)
        xy = [apply(T, nd.box.corners())[:, :2] for nd in fragment.nodes if nd.box is not None]
        hull = footprint(np.concatenate(xy)) if xy else None
        if hull is not None:
            out.setdefault(pose.session, []).append(hull)
    return out
