"""`sgalign graph --map M --format json --out FILE`: export a map's unified graph."""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

from sgalign_client.commands.connection import connect

FORMATS = ("json", "spark-dsg")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("graph", help="export a map's unified graph", description=(
        "Export a map's unified graph. Until cross-fragment merging exists every stored node is its own "
        "cluster (the JSON says \"merged\": false) and boxes stay in their own fragment's frame. "
        "spark-dsg writes the spark_dsg JSON that DynamicSceneGraph.load reads (nodes with a box only)."))
    p.add_argument("--map", required=True, dest="map_id")
    p.add_argument("--format", choices=FORMATS, default="json", help="output format (default %(default)s)")
    p.add_argument("--out", type=Path, required=True, help="output file ('-' for stdout)")
    p.add_argument("--page-size", type=int, default=1000, help="nodes per streamed page (default %(default)s)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from sgalign_client.commands.output import message_to_dict

    with connect(args) as client:
        graph = client.unified_graph(args.map_id, page_size=args.page_size)
    if args.format == "spark-dsg":
        fragment, skipped = graph_fragment(graph)
        from sgalign_client.io.spark_dsg import export_spark_dsg

        export_spark_dsg(fragment, args.out)
        print(f"wrote {len(fragment.nodes)} nodes and {len(fragment.edges)} edges of map {graph.map_id!r} to "
              f"{args.out} ({skipped} nodes without a box left out)")
        return 0
    doc = {
        "map_id": graph.map_id, "merged": graph.merged,
        "nodes": [message_to_dict(n) for n in graph.nodes], "edges": [message_to_dict(e) for e in graph.edges],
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


def graph_fragment(graph):  # noqa: ANN001, ANN201 - UnifiedGraph -> (Fragment, int)
    """The unified graph as a Fragment (node id = cluster id) of the fused nodes that have a box,
    and how many were left out."""
    from sgalign_client.fragment import Box, Edge, Fragment, Limits, Node

    nodes = []
    for n in graph.nodes:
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
    return fragment, len(graph.nodes) - len(nodes)
