"""Selecting modalities of a fragment (for benchmarks, ablations and cross-modal queries)."""

from __future__ import annotations

from typing import Iterable

from sgalign_client.fragment import MODALITIES, Fragment, Node


def parse_modalities(spec: str | Iterable[str]) -> frozenset[str]:
    """``"P,M,T"`` or ``"PMT"`` or an iterable of letters -> a validated frozenset."""
    if isinstance(spec, str):
        letters = [c for c in spec.replace(",", "").replace("+", "").replace(" ", "").upper()]
    else:
        letters = [str(c).upper() for c in spec]
    bad = sorted(set(letters) - set(MODALITIES))
    if bad:
        raise ValueError(f"unknown modalities {bad}; choose from {','.join(MODALITIES)}")
    if not letters:
        raise ValueError("no modality given")
    return frozenset(letters)


def restrict_node(node: Node, keep: frozenset[str]) -> Node | None:
    """The node with only the modalities in ``keep`` (None when nothing is left).

    The class ``label`` is text (a caption's first words), so it goes with T; the free
    ``attributes`` (colour, material, affordance) describe the annotated object, as the caption
    (T) and the structure encoder's box features (S) do, so they stay only with S or T. A
    "P only" or "M only" node thus carries no class name and no annotated colour: the semantic
    class is never a P or M cue (method.md), for any matcher.
    """
    changes: dict[str, object] = {}
    if "T" not in keep and node.label is not None:
        changes["label"] = None
    if not keep & {"S", "T"} and node.attributes:
        changes["attributes"] = {}
    if node.modalities <= keep:
        return node.replace(**changes) if changes else node
    if "P" not in keep:
        changes["points"] = None
        changes["colors"] = None
    if "M" not in keep:
        changes["mesh"] = None
    if "S" not in keep:
        changes["box"] = None
    if "T" not in keep:
        changes["caption"] = None
    if "R" not in keep:
        changes["referrals"] = ()
    remaining = node.modalities & keep
    if not remaining:
        return None
    return node.replace(**changes)


def restrict_modalities(fragment: Fragment, keep: Iterable[str]) -> Fragment:
    """Keep only the modalities in ``keep``; nodes left with none are dropped with their edges.
    Edges are the structure modality: they are kept only when ``S`` is kept."""
    keep_set = parse_modalities(keep)
    nodes = [n2 for n in fragment.nodes if (n2 := restrict_node(n, keep_set)) is not None]
    ids = {n.id for n in nodes}
    edges = [e for e in fragment.edges if "S" in keep_set and e.source in ids and e.target in ids]
    return fragment.replace(nodes=tuple(nodes), edges=tuple(edges))
