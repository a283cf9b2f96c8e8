"""The encode benchmark measures the fragment the issue names: 30 nodes, 512 points per object,
30 captions and 90 referrals; each modality set keeps only its modalities."""

from __future__ import annotations

from sgalign_server.bench_encode import benchmark_fragment, restrict


def test_benchmark_fragment_is_the_issue_fragment():
    f = benchmark_fragment()
    assert len(f.nodes) == 30
    assert all(n.points.shape == (512, 3) and n.colors.shape == (512, 3) and n.mesh is not None for n in f.nodes)
    assert sum(n.caption is not None for n in f.nodes) == 30
    assert sum(len(n.referrals) for n in f.nodes) == 90
    assert f.edges


def test_restrict_keeps_only_the_named_modalities():
    f = restrict(benchmark_fragment(), "P+M+S")
    assert f.modalities == frozenset({"P", "M", "S"})
    t = restrict(benchmark_fragment(), "T")
    assert t.modalities == frozenset({"T"}) and not t.edges
