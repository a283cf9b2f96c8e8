"""The trainer: augmentation, schedule, a real (tiny) run on synthetic scenes, resume, the CLI."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch

from sgalign_server.model.checkpoint import load_checkpoint
from sgalign_server.model.config import ModelConfig, TrainConfig
from sgalign_server.model.features import featurize
from sgalign_server.train import _lr_at, augment, load_train_config, train
from torch_threads import one_torch_thread  # noqa: F401 - autouse fixture

SMALL = ModelConfig(dim=32, head_hidden=32, fusion_hidden=32, point_widths=(16, 32), p_points=64, m_points=128,
                    gat_hidden=16)
TINY = TrainConfig(epochs=1, synthetic_scenes=2, synthetic_pairs=2, scannet_scans=0, scene0000_pairs=0,
                   val_synthetic_scenes=1, val_synthetic_pairs=1, batch_pairs=2, warmup_steps=1,
                   train_p_points=32, train_m_points=32, model=SMALL)


@pytest.fixture
def cache(tmp_path, monkeypatch):
    import sgalign_server.train as T

    monkeypatch.setenv("SGALIGN_CACHE", str(tmp_path / "cache"))
    monkeypatch.setitem(T.CHECK_SET, "synthetic", dict(T.CHECK_SET["synthetic"], scenes=1, pairs=1))
    return tmp_path


def test_augment_keeps_something_and_subsamples():
    from test_model_encoder import make_fragment

    ft = featurize(make_fragment(6), SMALL, {s: torch.zeros(384).numpy() for n in make_fragment(6).nodes
                                              for s in (n.caption, *n.referrals)})
    gen = torch.Generator().manual_seed(0)
    cfg = dataclasses.replace(TINY, modality_dropout=1.0, node_dropout=0.5)
    for _ in range(20):
        new, mask = augment(ft, cfg, gen)
        assert mask.any() and bool((mask <= ft.mask).all())
        assert new.p_points.shape[1] == 32 and new.m_points.shape[1] == 32
    assert ft.p_points.shape[1] == 64  # the cached inputs are untouched


def test_lr_warms_up_then_decays():
    cfg = dataclasses.replace(TINY, lr=1e-3, warmup_steps=10)
    assert _lr_at(0, 100, cfg) == pytest.approx(1e-4)
    assert _lr_at(10, 100, cfg) == pytest.approx(1e-3)
    assert _lr_at(99, 100, cfg) < 1e-5


def test_tiny_run_writes_weights_summary_and_resumes(cache):
    out = cache / "w.pt"
    s1 = train(TINY, out, data_root=cache / "no-data", run_dir=cache / "run", progress=False, command="test")
    model, cfg, meta, digest = load_checkpoint(out)
    assert cfg == SMALL and meta["command"] == "test" and s1["content_hash"] == digest
    summary = json.loads(out.with_suffix(".json").read_text())
    assert "synthetic" in summary["validation"] and "synthetic" in summary["check_set"]["figures"]
    assert 0 < summary["validation"]["synthetic"]["mrr"] <= 1
    # resume from the saved state and run one more epoch
    s2 = train(dataclasses.replace(TINY, epochs=2), cache / "w2.pt", data_root=cache / "no-data", run_dir=cache / "run",
               resume=cache / "run" / "train_state.pt", progress=False, check=False)
    assert [h["epoch"] for h in s2["history"]] == [1, 2]
    # the same seed gives the same weights
    train(TINY, cache / "w3.pt", data_root=cache / "no-data", run_dir=cache / "run3", progress=False, command="test",
          check=False)
    assert load_checkpoint(cache / "w3.pt")[3] == digest
    # the inference mesh points (ModelConfig.m_points) only shape validation inputs: the same weights
    other = dataclasses.replace(TINY, model=dataclasses.replace(SMALL, m_points=64))
    train(other, cache / "w4.pt", data_root=cache / "no-data", run_dir=cache / "run4", progress=False, check=False)
    a, b = load_checkpoint(cache / "w3.pt")[0].state_dict(), load_checkpoint(cache / "w4.pt")[0].state_dict()
    assert sorted(a) == sorted(b) and all(torch.equal(a[k], b[k]) for k in a)
    # the scan-to-CAD term trains the same parameters and changes them
    cross = dataclasses.replace(TINY, cross_pm=0.5)
    s5 = train(cross, cache / "w5.pt", data_root=cache / "no-data", run_dir=cache / "run5", progress=False, check=False)
    assert s5["train_config"]["cross_pm"] == 0.5
    c = load_checkpoint(cache / "w5.pt")[0].state_dict()
    assert sorted(c) == sorted(a) and not all(torch.equal(a[k], c[k]) for k in a)
    # both sides learning from it, identical meshes no negatives: it trains, and to other weights
    free = dataclasses.replace(cross, cross_pm_fixed=False, twin_negatives=False)
    s6 = train(free, cache / "w6.pt", data_root=cache / "no-data", run_dir=cache / "run6", progress=False, check=False)
    assert s6["train_config"]["twin_negatives"] is False
    f = load_checkpoint(cache / "w6.pt")[0].state_dict()
    assert not all(torch.equal(f[k], c[k]) for k in c)


def test_config_files(tmp_path):
    (tmp_path / "c.toml").write_text('epochs = 3\n[model]\ndim = 64\npoint_widths = [8, 16]\n')
    cfg = load_train_config(tmp_path / "c.toml")
    assert cfg.epochs == 3 and cfg.model.dim == 64 and cfg.model.point_widths == (8, 16)
    (tmp_path / "bad.json").write_text('{"epoch": 3}')
    with pytest.raises(ValueError, match="epoch"):
        load_train_config(tmp_path / "bad.json")


def test_mesh_groups_join_rigid_copies_of_one_mesh_across_both_sides():
    from sgalign_client.fragment import Fragment, Mesh, Node
    from sgalign_client.geometry import transform_fragment, yaw_transform
    from sgalign_server.train import mesh_groups

    box = np.array([[0, 0, 0], [1, 0, 0], [0, 2, 0], [0, 0, 0.5]], dtype=np.float32)
    tri = np.array([[0, 1, 2], [0, 1, 3], [0, 2, 3], [1, 2, 3]], dtype=np.int32)
    other = box * np.array([1.0, 1.0, 2.0], dtype=np.float32)
    moved = (box @ yaw_transform(0.7)[:3, :3].T.astype(np.float32)) + np.float32([3.0, -1.0, 0.0])
    a = Fragment(nodes=(Node(id="1", mesh=Mesh(box, tri)), Node(id="2", mesh=Mesh(moved, tri)),
                        Node(id="3", mesh=Mesh(other, tri)), Node(id="4", caption="a lamp")))
    b = transform_fragment(yaw_transform(-2.0, [5.0, 5.0, 0.0]), a)  # the other side, in its own frame
    ga, gb = mesh_groups(a, b)
    assert ga.tolist() == [0, 0, 1, -1] and gb.tolist() == [0, 0, 1, -1]


def test_warm_start_into_a_wider_network_then_training_only_p_and_m_keeps_every_other_weight(cache):
    """A run warm-started from a checkpoint computes exactly that checkpoint's embeddings at the
    start (the context columns added to the P and M heads start at zero), and ``train_only``
    leaves every other parameter bit for bit as it was: nodes without P or M embed as before."""
    from test_model_encoder import make_fragment

    from sgalign_server.train import freeze_except, warm_start

    base = cache / "base.pt"
    train(TINY, base, data_root=cache / "no-data", run_dir=cache / "run0", progress=False, check=False)
    base_model, _, _, _ = load_checkpoint(base)
    wide_cfg = dataclasses.replace(SMALL, point_context=True)
    from sgalign_server.model.checkpoint import build_model

    wide = build_model(wide_cfg)
    done = warm_start(wide, base)
    assert sorted(done["widened"]) == ["heads.M.net.0.weight", "heads.P.net.0.weight"] and not done["kept"]
    wide.eval()
    frag = make_fragment(6)
    table = {s: np.random.default_rng(len(s)).random(384).astype(np.float32) for n in frag.nodes
             for s in (n.caption, *n.referrals) if s}
    with torch.no_grad():
        before = base_model(featurize(frag, SMALL, table))["joint"]
        after = wide(featurize(frag, wide_cfg, table))["joint"]
    assert torch.equal(before, after)
    with pytest.raises(ValueError, match="train_only"):
        freeze_except(build_model(SMALL), ["no_such_module"])

    tuned = cache / "tuned.pt"
    cfg = dataclasses.replace(TINY, model=wide_cfg, init_weights=str(base), seed=1,
                              train_only=("point_p", "point_m", "heads.P", "heads.M"))
    train(cfg, tuned, data_root=cache / "no-data", run_dir=cache / "run1", progress=False, check=False)
    new_model, new_cfg, _, _ = load_checkpoint(tuned)
    assert new_cfg.point_context
    old = base_model.state_dict()
    moved = {n for n, t in new_model.state_dict().items()
             if n in old and (t.shape != old[n].shape or not torch.equal(t, old[n]))}
    assert moved and all(n.startswith(("point_p.", "point_m.", "heads.P.", "heads.M.")) for n in moved), moved
    assert any(n.startswith("heads.M.") for n in moved) and any(n.startswith("point_p.") for n in moved)
