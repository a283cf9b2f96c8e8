"""The values the use cases of :mod:`sgalign_server.maps` take and return (no protobuf, no gRPC)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from sgalign_client.fragment import Box, Fragment
from sgalign_server.matching.global_map import MergeConfig
from sgalign_server.matching.merge import FusedEdge
from sgalign_server.matching.verify import VerifyConfig
from sgalign_server.matching.registration import Registration, RegistrationConfig

if TYPE_CHECKING:
    from sgalign_server.store.repository import StoredFragment


@dataclass(frozen=True)
class Scope:
    """Where to search; the fields narrow each other; all empty = everything."""

    map_id: str = ""
    sessions: tuple[str, ...] = ()
    fragment_ids: tuple[str, ...] = ()


#: A query: the id of a stored fragment, or an inline fragment (encoded, never stored).
Query = str | Fragment


@dataclass(frozen=True)
class NodeMatch:
    node_id: int
    node_key: str
    fragment_id: str
    map_id: str
    session: str
    similarity: float
    rank: int


@dataclass(frozen=True)
class QueryNodeMatches:
    node_key: str
    matches: tuple[NodeMatch, ...]


@dataclass(frozen=True)
class OverlapScore:
    """A stored fragment scored against a query. ``registration`` is None when it failed."""

    fragment: StoredFragment
    alignment_score: float
    mutual_matches: int
    overlaps: bool
    registration: Registration | None


@dataclass(frozen=True)
class Correspondence:
    source_index: int
    reference_index: int
    similarity: float


@dataclass(frozen=True)
class Alignment:
    source: StoredFragment
    reference: StoredFragment
    matches: tuple[Correspondence, ...]
    alignment_score: float
    overlaps: bool
    registration: Registration | None


@dataclass(frozen=True)
class FragmentPose:
    """A fragment's place in its map: ``transform`` float64 (4, 4) fragment -> frame of component
    ``component`` (0 = the map frame, anchored by the map's first fragment)."""

    fragment_id: str
    session: str
    transform: np.ndarray
    component: int
    in_map_frame: bool


@dataclass(frozen=True)
class UploadResult:
    fragment: StoredFragment
    created: bool  # False: an earlier upload with the same key and content was returned
    overlaps: tuple[OverlapScore, ...]
    pose: FragmentPose | None = None


@dataclass(frozen=True)
class ClusterMember:
    node_id: int
    node_key: str
    fragment_id: str
    session: str
    similarity: float


@dataclass(frozen=True)
class FusedNode:
    cluster_id: int
    label: str | None
    caption: str | None
    box: Box | None
    members: tuple[ClusterMember, ...]
    component: int = 0  # the box (and points) are in this component's frame; 0 = the map frame
    points: np.ndarray | None = None  # float32 (K, 3) fused, voxel-downsampled, when asked for
    colors: np.ndarray | None = None  # uint8 (K, 3)


@dataclass(frozen=True)
class GraphPage:
    map_id: str
    page: int
    last: bool
    nodes: tuple[FusedNode, ...]
    edges: tuple[FusedEdge, ...]
    total_nodes: int
    merged: bool = False
    poses: tuple[FragmentPose, ...] = ()  # every fragment's pose, on the first page


@dataclass(frozen=True)
class MapsConfig:
    """Knobs of the use cases."""

    overlap_threshold: float = 0.4  # alignment score at which two fragments are said to overlap
    summary_size: int = 3  # stored fragments in an upload's overlap summary
    summary_icp: bool = False  # refine the summary's registrations by ICP (ScoreOverlap/AlignFragments always do)
    candidate_k: int = 10  # index hits per query node when looking for candidate fragments
    max_candidates: int = 20  # fragments scored exactly per overlap query (at least max_results)
    max_top_k: int = 1_000
    cache_fragments: int = 256  # stored fragments (embeddings + geometry) kept in memory
    cache_pairs: int = 4_096  # registrations of stored fragment pairs kept (up to about 8 KB each, 30-node pairs)
    registration: RegistrationConfig = field(default_factory=RegistrationConfig)
    merge: MergeConfig = field(default_factory=MergeConfig)  # verification, poses, fusion of the unified graph
    verify: VerifyConfig = field(default_factory=VerifyConfig)  # the overlap question's (lenient) verification
