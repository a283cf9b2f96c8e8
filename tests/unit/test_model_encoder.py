"""The whole encoder: Fragment -> (N, D) unit rows; invariance, subsets, empty input, checkpoints."""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np
import pytest
import torch

from sgalign_client.fragment import Box, Edge, Fragment, Mesh, Node
from sgalign_client.geometry import transform_fragment, yaw_transform
from sgalign_server.encoding import FragmentEncoder
from sgalign_server.model.checkpoint import build_model, load_checkpoint, save_checkpoint
from sgalign_server.model.config import ModelConfig
from sgalign_server.model.encoder import SGAlignerEncoder, load_encoder
from sgalign_server.model.text_encoder import TextEncoder
from torch_threads import one_torch_thread  # noqa: F401 - autouse fixture

SMALL = ModelConfig(dim=32, head_hidden=32, fusion_hidden=32, point_widths=(16, 32), p_points=64, m_points=128,
                    gat_hidden=16)


def make_fragment(n: int = 8, seed: int = 0) -> Fragment:
    """Hand-made objects with all five modalities and a few edges."""
    rng = np.random.default_rng(seed)
    cube_v = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], np.float32) - 0.5
    cube_f = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                       [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]], np.int32)
    nodes = []
    for i in range(n):
        size = rng.uniform(0.2, 1.2, 3)
        centre = np.array([rng.uniform(-3, 3), rng.uniform(-3, 3), size[2] / 2])
        pts = (rng.uniform(-0.5, 0.5, (int(rng.integers(80, 400)), 3)) * size + centre).astype(np.float32)
        nodes.append(Node(id=f"obj{i}", points=pts, colors=rng.integers(0, 255, (len(pts), 3)).astype(np.uint8),
                          mesh=Mesh((cube_v * size + centre).astype(np.float32), cube_f),
                          caption=f"a {['red', 'blue', 'green'][i % 3]} box number {i}",
                          referrals=(f"the box near box {i + 1}", "the box on the floor"),
                          box=Box(center=centre, size=size, yaw=float(rng.uniform(0, 3)))))
    edges = tuple(Edge(f"obj{i}", f"obj{(i + 1) % n}", "close by") for i in range(n - 1))
    return Fragment(nodes=tuple(nodes), edges=edges)


@pytest.fixture(scope="module")
def text() -> TextEncoder:
    return TextEncoder()


@pytest.fixture(scope="module")
def encoder(text) -> SGAlignerEncoder:
    torch.manual_seed(0)
    return SGAlignerEncoder(build_model(SMALL), SMALL, version="test", text=text)


def test_is_a_fragment_encoder_with_unit_rows(encoder):
    assert isinstance(encoder, FragmentEncoder)
    f = make_fragment()
    e = encoder.encode(f)
    assert e.shape == (8, 32) and e.dtype == np.float32
    assert np.allclose(np.linalg.norm(e, axis=1), 1.0, atol=1e-5)
    many = encoder.encode_many([f, make_fragment(3, 1)])
    assert np.allclose(many[0], e, atol=1e-6) and many[1].shape == (3, 32)


def test_empty_fragment(encoder):
    assert encoder.encode(Fragment(nodes=())).shape == (0, 32)


def test_joint_embedding_is_invariant_to_yaw_and_translation(encoder):
    f = make_fragment()
    e = encoder.encode(f)
    for yaw, t in ((0.9, (4.0, -3.0, 0.2)), (3.0, (-10.0, 2.0, -1.0))):
        moved = encoder.encode(transform_fragment(yaw_transform(yaw, t), f))
        assert (e * moved).sum(axis=1).min() >= 0.99


def test_any_modality_subset_embeds(encoder):
    subsets = ["".join(c) for r in range(1, 6) for c in itertools.combinations("PMSTR", r)]
    f = make_fragment(4)
    for subset, e in zip(subsets, encoder.encode_many([f.with_modalities(s) for s in subsets])):
        assert e.shape == (4, 32) and np.isfinite(e).all(), subset
        assert np.allclose(np.linalg.norm(e, axis=1), 1.0, atol=1e-5), subset


def test_single_modality_nodes_share_the_space(encoder):
    f = make_fragment(4)
    only_t = encoder.encode(f.with_modalities("T"))
    mixed = Fragment(nodes=(f.nodes[0].replace(points=None, colors=None, mesh=None, box=None, referrals=()),
                            f.nodes[1]))
    e = encoder.encode(mixed)
    assert np.allclose(e[0], only_t[0], atol=1e-5)  # a T-only node ignores its neighbours' modalities


def test_checkpoint_round_trip_and_version(tmp_path, text):
    torch.manual_seed(1)
    model = build_model(SMALL)
    path = tmp_path / "w.pt"
    digest = save_checkpoint(path, model, SMALL, {"note": "x"})
    loaded, cfg, meta, digest2 = load_checkpoint(path)
    assert cfg == SMALL and meta == {"note": "x"} and digest == digest2
    enc = load_encoder(path)
    assert enc.version == digest[:16] and enc.dim == 32
    ref = SGAlignerEncoder(model.eval(), SMALL, version="x", text=text).encode(make_fragment())
    assert np.allclose(enc.encode(make_fragment()), ref, atol=1e-6)
    torch.manual_seed(2)
    assert save_checkpoint(tmp_path / "w2.pt", build_model(SMALL), SMALL) != digest


def test_point_yaw_turns_round_trip_and_leave_earlier_versions_alone(tmp_path, text):
    assert "point_yaw_turns" not in SMALL.to_dict()  # at 1, as every earlier checkpoint: its hash is its own
    cfg = dataclasses.replace(SMALL, point_yaw_turns=2)
    assert cfg.to_dict()["point_yaw_turns"] == 2 and ModelConfig.from_dict(cfg.to_dict()) == cfg
    torch.manual_seed(1)
    model = build_model(cfg)
    path = tmp_path / "turns.pt"
    digest = save_checkpoint(path, model, cfg)
    _, loaded_cfg, _, digest2 = load_checkpoint(path)
    assert loaded_cfg.point_yaw_turns == 2 and digest2 == digest
    assert digest != save_checkpoint(tmp_path / "one.pt", model, SMALL)  # same weights, other network
    enc = load_encoder(path)
    f = make_fragment()
    e = enc.encode(f)
    for yaw, t in ((0.9, (4.0, -3.0, 0.2)), (3.0, (-10.0, 2.0, -1.0))):
        moved = enc.encode(transform_fragment(yaw_transform(yaw, t), f))
        assert (e * moved).sum(axis=1).min() >= 0.99


def test_checkpoint_rejects_edits_and_other_formats(tmp_path):
    path = tmp_path / "w.pt"
    save_checkpoint(path, build_model(SMALL), SMALL)
    payload = torch.load(path, weights_only=True)
    name = sorted(payload["state_dict"])[0]
    payload["state_dict"][name] = payload["state_dict"][name] + 1
    torch.save(payload, tmp_path / "edited.pt")
    with pytest.raises(ValueError, match="hash"):
        load_checkpoint(tmp_path / "edited.pt")
    payload["format_version"] = 99
    torch.save(payload, tmp_path / "future.pt")
    with pytest.raises(ValueError, match="format_version"):
        load_checkpoint(tmp_path / "future.pt")
    with pytest.raises(FileNotFoundError):
        load_checkpoint(tmp_path / "absent.pt")


def test_files_that_are_no_checkpoint_are_refused_by_name(tmp_path):
    import pickle

    save_checkpoint(tmp_path / "w.pt", build_model(SMALL), SMALL)
    good = torch.load(tmp_path / "w.pt", weights_only=True)
    (tmp_path / "random.pt").write_bytes(np.random.default_rng(0).bytes(4096))
    (tmp_path / "empty.pt").write_bytes(b"")
    (tmp_path / "text.pt").write_text("weights\n")
    (tmp_path / "folder.pt").mkdir()
    (tmp_path / "pickle.pt").write_bytes(pickle.dumps({"format": "x"}))
    torch.save({"a": torch.zeros(1)}, tmp_path / "foreign.pt")
    torch.save({k: v for k, v in good.items() if k != "config"}, tmp_path / "no_config.pt")
    torch.save({**good, "state_dict": {"w": [1, 2]}}, tmp_path / "bad_state.pt")
    for name in ("random", "empty", "text", "folder", "pickle", "foreign", "no_config", "bad_state"):
        with pytest.raises(ValueError, match=f"{name}.pt: not an? (readable )?sgalign model checkpoint"):
            load_checkpoint(tmp_path / f"{name}.pt")


def test_baseline_configuration_encodes(text):
    cfg = dataclasses.replace(SMALL, architecture="sgaligner", yaw_canonical=False)
    torch.manual_seed(0)
    enc = SGAlignerEncoder(build_model(cfg), cfg, version="b", text=text)
    e = enc.encode(make_fragment())
    assert e.shape == (8, 32) and np.allclose(np.linalg.norm(e, axis=1), 1.0, atol=1e-5)


def test_count_inputs_only_for_the_baseline(text):
    """The relation and caption-word counts are the baseline's inputs; SGAligner++ gets zeros of the same shapes."""
    frag = make_fragment()
    base = SGAlignerEncoder(build_model(dataclasses.replace(SMALL, architecture="sgaligner")),
                            dataclasses.replace(SMALL, architecture="sgaligner"), version="b", text=text).featurize([frag])[0]
    pp = SGAlignerEncoder(build_model(SMALL), SMALL, version="p", text=text).featurize([frag])[0]
    for name in ("rel_count", "attr_count", "s_centroid"):
        a, b = getattr(base, name), getattr(pp, name)
        assert a.shape == b.shape and float(a.abs().sum()) > 0 and float(b.abs().sum()) == 0, name


def test_cuda_asked_but_absent_is_an_error(encoder):
    if torch.cuda.is_available():
        pytest.skip("CUDA present")
    with pytest.raises(RuntimeError, match="CUDA"):
        SGAlignerEncoder(encoder.model, SMALL, version="x", device="cuda", text=encoder.text)


# -- mesh feature cache ---------------------------------------------------------------------------
def test_mesh_cache_returns_the_same_embedding_and_skips_the_meshes_it_holds(text):
    torch.manual_seed(0)
    model = build_model(SMALL)
    cached = SGAlignerEncoder(model, SMALL, version="c", text=text)
    plain = SGAlignerEncoder(model, SMALL, version="c", text=text, mesh_cache_size=0)
    assert plain.mesh_cache is None and len(cached.mesh_cache) == 0
    f = make_fragment()
    ref = plain.encode(f)
    first = cached.encode(f)  # all misses: sampled and encoded, then stored
    assert len(cached.mesh_cache) == 8 and cached.mesh_cache.misses == 8
    assert np.allclose(first, ref, atol=1e-6)
    ft = cached.featurize([f])[0]
    assert ft.m_todo.numel() == 0 and ft.m_points.shape[0] == 0  # every mesh known: nothing sampled
    again = cached.forward(ft)
    assert np.array_equal(again, first) and cached.mesh_cache.hits == 8
    # a fragment mixing known and new meshes: only the new ones go through the PointNet
    moved = f.nodes[0].mesh.vertices + np.float32(0.25)
    g = Fragment(nodes=(f.nodes[0].replace(mesh=Mesh(moved, f.nodes[0].mesh.faces)),) + f.nodes[1:], edges=f.edges)
    ft = cached.featurize([g])[0]
    assert ft.m_todo.tolist() == [0] and ft.m_points.shape[0] == 1
    assert np.allclose(cached.forward(ft), plain.encode(g), atol=1e-6)
    assert len(cached.mesh_cache) == 9


def test_mesh_cache_key_follows_the_bytes_and_the_lru_bound():
    from sgalign_server.model.features import MeshFeatureCache, mesh_key

    v = np.arange(12, dtype=np.float32).reshape(4, 3)
    f = np.array([[0, 1, 2], [0, 2, 3]], np.int32)
    k = mesh_key(Mesh(v, f), 128, True)
    assert k == mesh_key(Mesh(v.copy(), f.copy()), 128, True)
    assert k != mesh_key(Mesh(v + np.float32(1e-3), f), 128, True)
    assert k != mesh_key(Mesh(v, f[:, ::-1].copy()), 128, True)
    assert k != mesh_key(Mesh(v, f), 256, True) and k != mesh_key(Mesh(v, f), 128, False)
    cache = MeshFeatureCache(size=2)
    for i in range(3):
        cache.put(bytes([i]), np.full(4, i, np.float32))
    assert cache.get(bytes([0])) is None and cache.get(bytes([2]))[0] == 2 and len(cache) == 2
    assert not cache.get(bytes([1])).flags.writeable


def test_baseline_encoder_has_no_mesh_cache(text):
    cfg = dataclasses.replace(SMALL, architecture="sgaligner", yaw_canonical=False)
    enc = SGAlignerEncoder(build_model(cfg), cfg, version="b", text=text)
    assert enc.mesh_cache is None
    assert enc.featurize([make_fragment()])[0].m_pooled is None
