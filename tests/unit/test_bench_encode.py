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


def test_rows_time_the_mesh_cache_cold_and_warm_separately():
    import torch

    from sgalign_server.bench_encode import cache_label, run_benchmark
    from sgalign_server.model.checkpoint import build_model
    from sgalign_server.model.config import ModelConfig
    from sgalign_server.model.encoder import SGAlignerEncoder
    from sgalign_server.model.text_encoder import TextEncoder

    cfg = ModelConfig(dim=32, head_hidden=32, fusion_hidden=32, point_widths=(16, 32), p_points=64, m_points=128,
                      gat_hidden=16)
    torch.manual_seed(0)
    enc = SGAlignerEncoder(build_model(cfg), cfg, version="t", text=TextEncoder())
    before = torch.get_num_threads()
    try:
        rows = run_benchmark(enc, ("P+M", "S"), runs=2, warmup=1, threads=1, points=64)
    finally:
        torch.set_num_threads(before)
    assert [(r.modalities, r.cache) for r in rows] == [("P+M", "mesh cold"), ("P+M", "mesh warm"), ("S", "-")]
    cold, warm = rows[0], rows[1]
    assert warm.input_bytes_per_node < cold.input_bytes_per_node  # warm: no mesh samples fed
    assert len(enc.mesh_cache) == 30
    assert cache_label("cold", "warm") == "cold, mesh warm" and cache_label("warm", "-") == "warm"


def test_bench_encode_command_records_the_cpu_its_figures_come_from(tmp_path):
    import json
    import os

    import torch

    from sgalign_server.cli import main
    from sgalign_server.model.text_encoder import native_bf16

    before = torch.get_num_threads()
    try:
        rc = main(["bench", "encode", "--runs", "1", "--threads", "1", "--modalities", "S",
                   "--json", str(tmp_path / "encode.json")])
    finally:
        torch.set_num_threads(before)
    assert rc == 0
    out = json.loads((tmp_path / "encode.json").read_text())
    assert [r["modalities"] for r in out["rows"]] == ["S"]
    cpu = out["cpu"]
    assert torch.backends.cpu.get_cpu_capability() in cpu and f"{os.cpu_count()} CPUs" in cpu
    assert ("no native bfloat16" in cpu) == (not native_bf16())
