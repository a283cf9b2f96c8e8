"""Training SGAligner++ (or the SGAligner baseline) on sub-scan pairs, CPU-first.

Pairs come from the sub-scan protocol (:mod:`sgalign_server.data.protocol`) over synthetic
scenes, the ScanNet layouts of the train split and the real scene0000 points; validation pairs
come from held-out scans (synthetic scenes of another seed, ScanNet validation-split scans), never
trained on. Everything the frozen parts produce is computed once per run: the text embeddings
(with a disk cache outside the repository), point sampling and structure features, so an epoch
costs only the small networks. Per step: modality dropout (any subset per side, so cross-modal
pairs train), point jitter and subsampling, a random extra yaw for some objects.
"""

from __future__ import annotations

import json
import logging
import math
import os
import random
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from sgalign_server.data.pairs import ScenePair
from sgalign_server.model.checkpoint import build_model, save_checkpoint
from sgalign_server.model.config import TrainConfig
from sgalign_server.model.features import FragmentTensors, featurize, fragment_strings
from sgalign_server.model.losses import UncertaintyWeighting, alignment_terms, loss_names
from sgalign_server.model.text_encoder import TextEncoder, load_disk_cache, save_disk_cache, text_model_id

log = logging.getLogger(__name__)


def default_data_root() -> Path:
    env = os.environ.get("SGALIGN_DATA")
    return Path(env) if env else Path(__file__).resolve().parents[2].parent / "shared" / "data"


def default_cache_dir() -> Path:
    return Path(os.environ.get("SGALIGN_CACHE", Path.home() / ".cache" / "sgalign"))


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % (2**32))
    torch.manual_seed(seed)


# -- data --------------------------------------------------------------------------------------------

def _layout_scans(root: Path, split: str, n: int, seed: int) -> list:
    from sgalign_client.io.scannet import load_scannet_layout
    from sgalign_server.data import splits

    folder = root / "scannet-layouts" / "train"
    if not folder.exists() or n <= 0:
        return []
    ids = splits.select(sorted(p.stem for p in folder.glob("*.json")), split)
    if split == "train":
        ids = sorted(np.random.default_rng(seed).permutation(ids)[:n].tolist())
    else:
        ids = ids[:n]
    return [load_scannet_layout(folder / f"{i}.json") for i in ids]


def _scene0000(root: Path):
    from sgalign_client.io.scannet import load_scannet_points

    npz = root / "scannet-scene0000" / "scene0000_00.npz"
    layout = root / "scannet-layouts" / "train" / "scene0000_00.json"
    if not npz.exists():
        return None
    return load_scannet_points(npz, layout if layout.exists() else None)


def _synthetic(n: int, seed: int) -> list:
    if n <= 0:
        return []
    try:
        from sgalign_server.data.synthetic import generate_scenes
    except ImportError:
        log.warning("sgalign_server.data.synthetic is not available: no synthetic scenes")
        return []
    return list(generate_scenes(n, seed))


def _derive(fragment, letters: Sequence[str], rng: np.random.Generator):
    """The data derivers on one sub-scan after cropping (what each robot sees). Local guard: a
    sub-scan of at most 3 nodes gets ``k_nearest = nodes - 1`` structure edges (the deriver's
    default pairs a node with itself there, which the domain model refuses)."""
    from sgalign_server.data import derive as d
    from sgalign_server.data.protocol import derive_fragment

    if "S" in letters and not fragment.edges and 1 < len(fragment.nodes) <= 3:
        fragment = d.derive_structure_edges(fragment, k_nearest=len(fragment.nodes) - 1)
    return derive_fragment(fragment, letters, rng)


def derived_pairs(scans: list, n_pairs: int, seed: int, letters: Sequence[str] = (), noise: float = 0.0) -> list[ScenePair]:
    """Positive pairs with a random transform, ``letters`` derived per sub-scan (as evaluate does)."""
    from sgalign_server.data.protocol import make_pairs

    pairs = make_pairs(scans, n_pairs, seed, negatives=False, transform="random", noise=noise)
    if not letters:
        return pairs
    rng = np.random.default_rng(seed)
    out = []
    for p in pairs:
        src, ref = _derive(p.source, letters, rng), _derive(p.reference, letters, rng)
        out.append(ScenePair(src, ref, p.correspondences, p.overlap, p.T_ref_from_src, p.scan_id,
                             p.derived | frozenset(letters), p.meta))
    return out


def build_pair_sets(cfg: TrainConfig, root: Path) -> tuple[list[ScenePair], dict[str, list[ScenePair]]]:
    """(training pairs, {validation set name: pairs}); all positives with a random transform."""
    s = cfg.seed
    train: list[ScenePair] = []
    val: dict[str, list[ScenePair]] = {}
    syn = _synthetic(cfg.synthetic_scenes, cfg.synthetic_seed + s)
    if syn and cfg.synthetic_pairs:
        train += derived_pairs(syn, cfg.synthetic_pairs, s + 1)
        vsyn = _synthetic(cfg.val_synthetic_scenes, cfg.val_synthetic_seed)
        if vsyn and cfg.val_synthetic_pairs:
            val["synthetic"] = derived_pairs(vsyn, cfg.val_synthetic_pairs, 7)
    lay = _layout_scans(root, "train", cfg.scannet_scans, s)
    if lay and cfg.scannet_pairs:
        train += derived_pairs(lay, cfg.scannet_pairs, s + 2, ("S", "T", "R"))
        vlay = _layout_scans(root, "validation", cfg.val_scannet_scans, 0)
        if vlay and cfg.val_scannet_pairs:
            val["scannet-layouts"] = derived_pairs(vlay, cfg.val_scannet_pairs, 7, ("S", "T", "R"))
    if cfg.scene0000_pairs:
        scan = _scene0000(root)
        if scan is not None:
            train += derived_pairs([scan], cfg.scene0000_pairs, s + 3, ("S", "T"), noise=cfg.point_noise)
    if not train:
        raise RuntimeError(f"no training data: neither synthetic scenes nor ScanNet layouts under {root}")
    return train, val


@dataclass
class PreparedPair:
    """One pair as model inputs: the two fragments' tensors and the anchors int64 (A, 2)."""

    src: FragmentTensors
    ref: FragmentTensors
    anchors: torch.Tensor
    name: str
    scan: str = ""
    twins: tuple[torch.Tensor, torch.Tensor] | None = None  # (src, ref) mesh groups, :func:`mesh_groups`


def mesh_shape_key(vertices: np.ndarray, faces: np.ndarray) -> bytes:
    """A key equal for two copies of one mesh that differ by a rotation about +z and a translation
    (twin instances of one catalogue model placed in a room): the faces, and each vertex's distance
    to the first one and height above it, to the millimetre."""
    v = np.asarray(vertices, dtype=np.float64)
    if not len(v):
        return b""
    d = v - v[0]
    inv = np.round(np.stack([np.linalg.norm(d, axis=1), d[:, 2]], axis=1) * 1000).astype(np.int64)
    return np.asarray(faces, dtype=np.int64).tobytes() + b"|" + inv.tobytes()


def mesh_groups(*fragments) -> tuple[torch.Tensor, ...]:  # noqa: ANN002 - Fragments
    """Per fragment int64 (N,): one group id per distinct mesh shape across all of ``fragments``
    (:func:`mesh_shape_key`), -1 for nodes without a mesh."""
    ids: dict[bytes, int] = {}
    out = []
    for f in fragments:
        g = [-1 if n.mesh is None else ids.setdefault(mesh_shape_key(n.mesh.vertices, n.mesh.faces), len(ids))
             for n in f.nodes]
        out.append(torch.as_tensor(g, dtype=torch.int64))
    return tuple(out)


def anchor_rows(pair: ScenePair) -> np.ndarray:
    si = {n: i for i, n in enumerate(pair.source.node_ids)}
    ri = {n: i for i, n in enumerate(pair.reference.node_ids)}
    return np.array([(si[a], ri[b]) for a, b in pair.correspondences if a in si and b in ri], dtype=np.int64).reshape(-1, 2)


def embed_all_strings(pairs: Sequence[ScenePair], text: TextEncoder, cache_file: Path | None) -> dict[str, np.ndarray]:
    """Every string of every pair embedded once (disk cache first), as {string: vector}."""
    strings = sorted({s for p in pairs for f in (p.source, p.reference) for s in fragment_strings(f)})
    known: dict[str, np.ndarray] = {}
    if cache_file is not None:
        texts, vecs = load_disk_cache(cache_file)
        known = dict(zip(texts, vecs))
    missing = [s for s in strings if s not in known]
    log.info("text: %d distinct strings, %d cached, %d to encode", len(strings), len(strings) - len(missing), len(missing))
    if missing:
        t0 = time.perf_counter()
        chunk = 8192  # the cache is written after each chunk, so an interrupted run keeps its work
        for i in range(0, len(missing), chunk):
            part = missing[i:i + chunk]
            known.update(zip(part, text._forward(part)))
            if cache_file is not None:
                keys = sorted(known)
                save_disk_cache(cache_file, keys, np.stack([known[k] for k in keys]))
        log.info("text: encoded %d strings in %.1f s", len(missing), time.perf_counter() - t0)
    return {s: known[s] for s in strings}


def prepare_pairs(pairs: Sequence[ScenePair], cfg: TrainConfig, table: dict[str, np.ndarray], name: str,
                  train: bool) -> list[PreparedPair]:
    m = cfg.model
    kp = m.p_points
    km = max(cfg.train_m_points, 1) * 2 if train else m.m_points
    out = []
    for p in pairs:
        a = anchor_rows(p)
        if train and len(a) == 0:
            continue
        twins = mesh_groups(p.source, p.reference) if not cfg.twin_negatives else None
        out.append(PreparedPair(featurize(p.source, m, table, kp, km), featurize(p.reference, m, table, kp, km),
                                torch.as_tensor(a), name, p.scan_id, twins))
    return out


# -- augmentation --------------------------------------------------------------------------------

def _subsample_points(pts: torch.Tensor, logr: torch.Tensor, k: int, noise: float, yaw_p: float,
                      gen: torch.Generator) -> torch.Tensor:
    """(B, K, 7) -> (B, k, 7): a random subset of each object's points, jittered, some re-yawed."""
    b, kk, _ = pts.shape
    if b == 0:
        return pts[:, :k]
    if k < kk:
        idx = torch.rand((b, kk), generator=gen).argsort(dim=1)[:, :k]  # (B, k)
        pts = torch.gather(pts, 1, idx.unsqueeze(-1).expand(-1, -1, pts.shape[2]))
    else:
        pts = pts.clone()
    if noise > 0:
        scale = (noise / torch.exp(logr)).clamp(max=0.05)[:, None, None]  # metres -> unit-sphere units
        pts[:, :, :3] = pts[:, :, :3] + torch.randn(pts[:, :, :3].shape, generator=gen) * scale
    if yaw_p > 0:
        turn = torch.rand(b, generator=gen) < yaw_p
        if turn.any():
            ang = torch.rand(int(turn.sum()), generator=gen) * 2 * math.pi
            c, s = torch.cos(ang)[:, None], torch.sin(ang)[:, None]
            x, y = pts[turn, :, 0], pts[turn, :, 1]
            sub = pts[turn]
            sub[:, :, 0], sub[:, :, 1] = c * x - s * y, s * x + c * y
            pts[turn] = sub
    return pts


def augment(ft: FragmentTensors, cfg: TrainConfig, gen: torch.Generator) -> tuple[FragmentTensors, torch.Tensor]:
    """A jittered copy of the point inputs and a modality-dropout mask (N, 5)."""
    new = FragmentTensors(**ft.__dict__)
    new.p_points = _subsample_points(ft.p_points, ft.p_logr, cfg.train_p_points, cfg.point_noise, cfg.yaw_augment, gen)
    new.m_points = _subsample_points(ft.m_points, ft.m_logr, cfg.train_m_points, 0.0, cfg.yaw_augment, gen)
    mask = ft.mask.clone()
    if ft.n == 0:
        return new, mask
    present = mask.any(0)
    if float(torch.rand((), generator=gen)) < cfg.modality_dropout and int(present.sum()) > 1:
        keep = (torch.rand(5, generator=gen) < 0.5) & present
        if not keep.any():
            choices = present.nonzero(as_tuple=True)[0]
            keep[choices[torch.randint(len(choices), (1,), generator=gen)]] = True
        mask &= keep[None, :]
    if cfg.node_dropout > 0:
        counts = mask.sum(1)
        hit = (torch.rand(ft.n, generator=gen) < cfg.node_dropout) & (counts >= 2)
        for i in hit.nonzero(as_tuple=True)[0].tolist():
            have = mask[i].nonzero(as_tuple=True)[0]
            mask[i, have[torch.randint(len(have), (1,), generator=gen)]] = False
    return new, mask


# -- validation ----------------------------------------------------------------------------------

@torch.no_grad()
def evaluate_prepared(model: torch.nn.Module, prepared: Sequence[PreparedPair], device: torch.device) -> dict:
    """SGAligner-convention MRR / Hits@1,3,5 pooled over the anchors of all pairs."""
    from sgalign_server.matching import metrics as M

    model.eval()
    ranks = []
    for pp in prepared:
        es = model(pp.src.to(device))["joint"].cpu().numpy()
        er = model(pp.ref.to(device))["joint"].cpu().numpy()
        ranks.append(M.sgaligner_ranks(es, er, pp.anchors.numpy()))
    r = M.pooled_rank_metrics(ranks)
    return {"mrr": float(r.mrr), "hits@1": float(r.hits[1]), "hits@3": float(r.hits[3]), "hits@5": float(r.hits[5]),
            "anchors": int(r.n), "pairs": len(prepared)}


# -- the recorded check set -----------------------------------------------------------------------

CHECK_SET = {"synthetic": {"scenes": 4, "scene_seed": 20_000, "pairs": 8, "pair_seed": 7},
             "scannet-layouts": {"scans": 10, "split": "validation", "pairs": 10, "pair_seed": 7, "derive": "S,T,R"}}


def check_pairs(root: Path) -> dict[str, list[ScenePair]]:
    """The small fixed held-out pair sets the shipped weights' figures are recorded on."""
    out: dict[str, list[ScenePair]] = {}
    c = CHECK_SET["synthetic"]
    syn = _synthetic(c["scenes"], c["scene_seed"])
    if syn:
        out["synthetic"] = derived_pairs(syn, c["pairs"], c["pair_seed"])
    c = CHECK_SET["scannet-layouts"]
    lay = _layout_scans(root, c["split"], c["scans"], 0)
    if lay:
        out["scannet-layouts"] = derived_pairs(lay, c["pairs"], c["pair_seed"], tuple(c["derive"].split(",")))
    return out


def check_figures(encoder, pair_sets: dict[str, list[ScenePair]]) -> dict:
    """SGAligner-convention MRR/Hits@1 of ``encoder`` (any FragmentEncoder) on each pair set."""
    from sgalign_server.matching import metrics as M

    out = {}
    for name, pairs in pair_sets.items():
        ranks = []
        for p in pairs:
            es, er = encoder.encode_many([p.source, p.reference])
            ranks.append(M.sgaligner_ranks(es, er, anchor_rows(p)))
        r = M.pooled_rank_metrics(ranks)
        out[name] = {"mrr": float(r.mrr), "hits@1": float(r.hits[1]), "anchors": int(r.n), "pairs": len(pairs)}
    return out


# -- the loop ------------------------------------------------------------------------------------

def warm_start(model: torch.nn.Module, path: Path) -> dict[str, list[str]]:
    """Load a checkpoint's tensors into ``model`` by name: equal shapes are copied; a 2-D weight
    that has more input columns here (a first layer fed extra features, appended last) gets the
    checkpoint's columns and zeros for the rest, so the network computes exactly what the
    checkpoint did until training moves those columns. Returns the names by what happened
    ("copied", "widened", "kept": not in the checkpoint); raises on any other shape mismatch."""
    payload = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(payload, dict) or "state_dict" not in payload:
        raise ValueError(f"init_weights: {path} is not an sgalign model checkpoint")
    source = payload["state_dict"]
    done: dict[str, list[str]] = {"copied": [], "widened": [], "kept": []}
    with torch.no_grad():
        for name, t in model.state_dict().items():
            s = source.get(name)
            if s is None:
                done["kept"].append(name)
            elif s.shape == t.shape:
                t.copy_(s)
                done["copied"].append(name)
            elif s.dim() == 2 and t.dim() == 2 and s.shape[0] == t.shape[0] and s.shape[1] < t.shape[1]:
                t.zero_()
                t[:, :s.shape[1]] = s
                done["widened"].append(name)
            else:
                raise ValueError(f"init_weights: {name} is {tuple(s.shape)} in {path}, {tuple(t.shape)} here")
    unused = sorted(set(source) - set(model.state_dict()))
    if unused:
        raise ValueError(f"init_weights: {path} has tensors this network lacks: {unused[:5]}")
    return done


def freeze_except(model: torch.nn.Module, prefixes: Sequence[str]) -> list[str]:
    """Only parameters under the module names ``prefixes`` keep ``requires_grad``; returns their names."""
    names = [n for n, _ in model.named_parameters()]
    bad = [p for p in prefixes if not any(n == p or n.startswith(p + ".") for n in names)]
    if bad:
        raise ValueError(f"train_only: no parameters under {bad}")
    trained = []
    for n, p in model.named_parameters():
        p.requires_grad_(any(n == q or n.startswith(q + ".") for q in prefixes))
        if p.requires_grad:
            trained.append(n)
    return trained


def _lr_at(step: int, total: int, cfg: TrainConfig) -> float:
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    t = (step - cfg.warmup_steps) / max(1, total - cfg.warmup_steps)
    return cfg.lr * 0.5 * (1 + math.cos(math.pi * min(1.0, t)))


def train(cfg: TrainConfig, out: Path, *, data_root: Path | None = None, resume: Path | None = None,
          device: str = "cpu", run_dir: Path | None = None, progress: bool = True, command: str = "",
          check: bool = True) -> dict:
    """Train, write the checkpoint to ``out`` and a summary JSON beside it; returns the summary.

    With ``check`` the summary also records the figures of the written weights on the fixed
    :data:`CHECK_SET` (what tests/integration/test_shipped_weights.py reproduces)."""
    from tqdm import tqdm

    t_start = time.perf_counter()
    torch.set_num_threads(cfg.threads)
    seed_everything(cfg.seed)
    dev = torch.device(device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise RuntimeError("--device cuda: CUDA is not available")
    root = data_root or default_data_root()
    run_dir = run_dir or default_cache_dir() / "runs" / out.stem
    run_dir.mkdir(parents=True, exist_ok=True)
    state_file = run_dir / "train_state.pt"

    t0 = time.perf_counter()
    train_pairs, val_sets = build_pair_sets(cfg, root)
    log.info("data: %d training pairs, validation %s (%.1f s)", len(train_pairs),
             {k: len(v) for k, v in val_sets.items()}, time.perf_counter() - t0)
    text = TextEncoder(device="cpu", cache_size=1 << 30, precision="fp32")  # the disk cache holds fp32 vectors
    all_pairs = list(train_pairs) + [p for v in val_sets.values() for p in v]
    table = embed_all_strings(all_pairs, text, default_cache_dir() / "text" / f"{text_model_id()}.npz")
    t0 = time.perf_counter()
    prepared = prepare_pairs(train_pairs, cfg, table, "train", train=True)
    val_prepared = {k: prepare_pairs(v, cfg, table, k, train=False) for k, v in val_sets.items()}
    prep_s = time.perf_counter() - t0
    log.info("features: %d training pairs prepared in %.1f s", len(prepared), prep_s)

    model = build_model(cfg.model)
    if cfg.init_weights:
        started = warm_start(model, Path(cfg.init_weights))
        log.info("warm start from %s: %s", cfg.init_weights, {k: len(v) for k, v in started.items()})
    if cfg.train_only:
        trained = freeze_except(model, cfg.train_only)
        log.info("training %d parameter tensors under %s; the rest stay as initialised", len(trained), list(cfg.train_only))
    model = model.to(dev)
    cross = (("P", "M"),) if cfg.cross_pm > 0 and {"P", "M"} <= set(model.modalities) else ()
    weighting = UncertaintyWeighting(loss_names(model.modalities)).to(dev)
    params = [p for p in model.parameters() if p.requires_grad] + list(weighting.parameters())
    # foreach: one fused step over all tensors (the per-tensor loop is torch's CPU default); the same
    # weights bit for bit (both stages' configs, checked on small runs), a few % less training time
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay, foreach=True)
    steps_per_epoch = math.ceil(len(prepared) / cfg.batch_pairs)
    total_steps = cfg.epochs * steps_per_epoch
    start_epoch, step, history, trained_s = 0, 0, [], 0.0
    gen = torch.Generator().manual_seed(cfg.seed)
    if resume is not None:
        st = torch.load(resume, map_location="cpu", weights_only=False)
        model.load_state_dict(st["model"])
        weighting.load_state_dict(st["weighting"])
        opt.load_state_dict(st["optimizer"])
        start_epoch, step, history, trained_s = st["epoch"], st["step"], st["history"], st.get("trained_s", 0.0)
        gen.set_state(st["generator"])
        random.setstate(st["py_random"])
        np.random.set_state(st["np_random"])
        torch.set_rng_state(st["torch_random"])
        log.info("resumed from %s at epoch %d", resume, start_epoch)

    mods = model.modalities
    for epoch in range(start_epoch, cfg.epochs):
        t_epoch = time.perf_counter()
        model.train()
        order = torch.randperm(len(prepared), generator=gen).tolist()
        bar = tqdm(range(steps_per_epoch), desc=f"epoch {epoch + 1}/{cfg.epochs}", disable=not progress,
                   file=sys.stderr, dynamic_ncols=True, mininterval=2.0)
        losses = []
        for b in bar:
            batch = order[b * cfg.batch_pairs:(b + 1) * cfg.batch_pairs]
            for g in opt.param_groups:
                g["lr"] = _lr_at(step, total_steps, cfg)
            opt.zero_grad(set_to_none=True)
            outs = []
            for idx in batch:
                pp = prepared[idx]
                src, ms = augment(pp.src, cfg, gen)
                ref, mr = augment(pp.ref, cfg, gen)
                outs.append((model(src.to(dev), ms.to(dev)), model(ref.to(dev), mr.to(dev)), pp))
            loss = torch.zeros((), device=dev)
            for k, (o_s, o_r, pp) in enumerate(outs):
                extra = None
                if cfg.batch_negatives and len(outs) > 1:
                    # nodes of the batch's other scans: a wall here must not match a wall there
                    others = [o["joint"][o["mask"].any(1)] for j, (a, b, q) in enumerate(outs)
                              if j != k and q.scan != pp.scan for o in (a, b)]
                    extra = torch.cat(others) if others else None
                twins = None if pp.twins is None else tuple(t.to(dev) for t in pp.twins)
                terms = alignment_terms(o_s, o_r, pp.anchors.to(dev), mods, cfg.model.icl_temperature,
                                        cfg.model.ial_temperature, extra, cross, cfg.cross_pm_fixed, twins)
                pm = terms.pop("icl_PM", None)
                if pm is not None:
                    loss = loss + cfg.cross_pm * pm / len(outs)
                loss = loss + weighting(terms) / len(outs)
            if loss.requires_grad:
                loss.backward()
            total = float(loss.detach())
            torch.nn.utils.clip_grad_norm_(params, 5.0)
            opt.step()
            step += 1
            losses.append(total)
            bar.set_postfix(loss=f"{np.mean(losses[-20:]):.3f}")
        bar.close()
        trained_s += time.perf_counter() - t_epoch
        row = {"epoch": epoch + 1, "loss": float(np.mean(losses)) if losses else None, "seconds": round(trained_s, 1)}
        if (epoch + 1) % cfg.val_every == 0 or epoch + 1 == cfg.epochs:
            for name, vp in val_prepared.items():
                row[f"val_{name}_mrr"] = round(evaluate_prepared(model, vp, dev)["mrr"], 4)
        history.append(row)
        msg = " ".join(f"{k}={v}" for k, v in row.items())
        print(f"[train] {msg}", file=sys.stderr, flush=True)
        torch.save({"model": model.state_dict(), "weighting": weighting.state_dict(), "optimizer": opt.state_dict(),
                    "epoch": epoch + 1, "step": step, "history": history, "trained_s": trained_s,
                    "generator": gen.get_state(), "py_random": random.getstate(), "np_random": np.random.get_state(),
                    "torch_random": torch.get_rng_state(), "config": cfg.to_dict()}, state_file)

    model = model.cpu().eval()
    final = {name: evaluate_prepared(model, vp, torch.device("cpu")) for name, vp in val_prepared.items()}
    wall = time.perf_counter() - t_start
    meta = {"command": command, "train_config": cfg.to_dict(), "history": history, "validation": final,
            "train_seconds": round(trained_s, 1), "wall_seconds": round(wall, 1), "threads": cfg.threads,
            "device": device, "train_pairs": len(prepared),
            "loss_weights": {n: float(torch.exp(-v)) for n, v in zip(weighting.names, weighting.log_vars.detach())}}
    digest = save_checkpoint(out, model, cfg.model, meta)
    from sgalign_server.model.encoder import load_encoder

    check = check_figures(load_encoder(out), check_pairs(root)) if check else {}
    summary = {"weights": out.name, "version": digest[:16], "content_hash": digest, **meta,
               "check_set": {"spec": CHECK_SET, "figures": check, "tolerance": 0.01}}
    out.with_suffix(".json").write_text(json.dumps(summary, indent=2, sort_keys=True))
    log.info("wrote %s (version %s) in %.1f s wall", out, digest[:16], wall)
    return summary


def load_train_config(path: Path | None) -> TrainConfig:
    """A TrainConfig from a .json or .toml file (fields of TrainConfig; ``[model]`` for ModelConfig)."""
    if path is None:
        return TrainConfig()
    text = Path(path).read_text()
    if str(path).endswith(".toml"):
        import tomllib

        data = tomllib.loads(text)
    else:
        data = json.loads(text)
    return TrainConfig.from_dict(data)
