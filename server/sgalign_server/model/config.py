"""The model configuration: everything needed to rebuild the network from a checkpoint alone."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

#: The order of the modality axis in every (N, K, D) tensor.
MODALITY_ORDER: tuple[str, ...] = ("P", "M", "S", "T", "R")


#: ModelConfig fields added after weights were shipped, with the value every checkpoint without
#: them implies (ModelConfig.to_dict leaves them out at that value).
_LATER_FIELDS: dict[str, object] = {"point_yaw_turns": 1, "point_context": False}


@dataclass(frozen=True)
class ModelConfig:
    architecture: str = "sgaligner++"  # "sgaligner++" (this method) or "sgaligner" (the baseline)
    modalities: tuple[str, ...] = MODALITY_ORDER  # modalities the model has encoders for
    dim: int = 512  # D, the joint embedding size
    head_hidden: int = 256  # hidden width of every 3-layer projection head
    fusion_hidden: int = 512  # hidden width of the fusion MLP
    # -- P and M (PointNet) --
    point_widths: tuple[int, ...] = (64, 128, 256)  # per-point MLP widths; the last is the pooled size
    p_points: int = 512  # points per object cloud after farthest point sampling (inference)
    m_points: int = 2048  # points sampled uniformly by area on a mesh (inference)
    fps_presample: int = 8192  # clouds above this are first subsampled (seeded) before FPS
    yaw_canonical: bool = True  # rotate each object to its PCA yaw (yaw invariance by construction)
    # P and M PointNet features averaged over 1, 2 (+180 deg) or 4 (+-90 deg too) turns of the
    # canonical frame about +z: blind to the PCA frame's sign (and axis) choice (point_encoder.PointNet)
    point_yaw_turns: int = 1
    # P and M features also get the object's place under gravity: its bottom and top above the
    # fragment's floor and its log extents (point_encoder.context_features); a CAD mesh and a scan of
    # one object then share their height and size, which their unit-sphere shapes do not say
    point_context: bool = False
    use_color: bool = True  # feed per-point RGB (with a presence flag) to the P PointNet
    # -- S (structure graph) --
    gat_hidden: int = 128  # GAT hidden units (two layers)
    gat_heads: int = 2  # attention heads per GAT layer (averaged)
    relation_buckets: int = 16  # relation strings are hashed into this many types
    knn: int = 4  # nearest boxes whose distances / relative heights are node features
    use_layout_color: bool = True  # S node features include the object's mean colour when known
    # -- T and R (frozen text encoder) --
    text_dim: int = 384  # all-MiniLM-L6-v2 output size
    text_cache_size: int = 8192  # LRU cache of string embeddings (entries)
    # -- losses --
    icl_temperature: float = 0.1  # intra-modal contrastive temperature (SGAligner)
    ial_temperature: float = 1.0  # inter-modal alignment softmax temperature (SGAligner)
    dropout: float = 0.0  # dropout inside projection heads

    def to_dict(self) -> dict:
        """The fields as a dict, without those added after checkpoints were shipped while they keep
        the value those checkpoints imply (:data:`_LATER_FIELDS`): the dict, and so the content
        hash (the model version stored with every embedding), of an earlier model stays its own."""
        d = dataclasses.asdict(self)
        for name, implied in _LATER_FIELDS.items():
            if d[name] == implied:
                del d[name]
        return d

    @staticmethod
    def from_dict(d: dict) -> "ModelConfig":
        known = {f.name for f in dataclasses.fields(ModelConfig)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"model config: unknown fields {unknown}")
        kw = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}
        return ModelConfig(**kw)


@dataclass(frozen=True)
class TrainConfig:
    seed: int = 0  # seeds random, numpy and torch
    epochs: int = 10  # passes over the training pairs
    lr: float = 1e-3  # AdamW peak learning rate (cosine schedule)
    weight_decay: float = 1e-4  # AdamW weight decay
    batch_pairs: int = 4  # pairs per optimiser step
    batch_negatives: bool = True  # other scans' nodes in the batch are extra negatives of the joint ICL
    warmup_steps: int = 20  # linear warm-up steps
    synthetic_scenes: int = 80  # synthetic scenes generated for training
    synthetic_pairs: int = 320  # training pairs drawn from them
    scannet_scans: int = 600  # ScanNet layout train-split scans used (0 = none)
    scannet_pairs: int = 1200  # training pairs drawn from them (S, T, R derived per sub-scan)
    scene0000_pairs: int = 40  # pairs from the real scene0000 point cloud (0 = none)
    val_synthetic_scenes: int = 12  # held-out synthetic scenes (other seed) for validation
    val_synthetic_pairs: int = 24  # validation pairs from them
    val_scannet_scans: int = 40  # validation-split ScanNet scans
    val_scannet_pairs: int = 60  # validation pairs from them
    modality_dropout: float = 0.5  # probability that a side keeps only a random subset of modalities
    node_dropout: float = 0.1  # probability that one node loses one random modality (if it has two+)
    point_noise: float = 0.005  # metres, Gaussian jitter on object points before canonicalisation
    yaw_augment: float = 0.25  # probability that an object's canonical points get a random extra yaw
    train_p_points: int = 256  # points per P cloud fed in training (random subset of the FPS set)
    train_m_points: int = 512  # points per mesh fed in training (random subset of the sampled set)
    # weight of an extra ICL term of one side's P embeddings (held fixed) against the other's M (scan to
    # CAD), both ways: M learns to land where P does (losses.alignment_terms); added outside the
    # uncertainty weighting, which would rescale any fixed weight to about 1 (0 = off; RESULTS section 0b)
    cross_pm: float = 0.0
    cross_pm_fixed: bool = True  # hold the P side of that term fixed (False: both P and M learn from it)
    # identical meshes (twin instances of one catalogue model, e.g. the chairs around a table) are
    # negatives of the M ICL and the P <-> M term; False leaves them out, since no M embedding can
    # tell two identical meshes apart (the pair's own partner stays the target)
    twin_negatives: bool = True
    # warm start: a checkpoint whose weights initialise the network (tensors of the same name; the
    # columns a wider first layer adds start at zero, so the start computes what that checkpoint did)
    init_weights: str = ""
    # train only the parameters under these module names (e.g. "point_p", "heads.P"); () = all.
    # Everything else keeps the initial weights bit for bit, so nodes without those modalities embed
    # exactly as they did
    train_only: tuple[str, ...] = ()
    threads: int = 1  # torch.set_num_threads: on the shared 2-core machine 2 threads ran 30x slower (spin contention)
    val_every: int = 1  # epochs between validation runs
    synthetic_seed: int = 10_000  # synthetic training scenes come from this seed (+ seed); far from eval seeds
    val_synthetic_seed: int = 20_000  # synthetic validation scenes
    model: ModelConfig = field(default_factory=ModelConfig)  # the network

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @staticmethod
    def from_dict(d: dict) -> "TrainConfig":
        d = dict(d)
        model = ModelConfig.from_dict(d.pop("model", {}) or {})
        known = {f.name for f in dataclasses.fields(TrainConfig)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"train config: unknown fields {unknown}")
        return TrainConfig(model=model, **{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})
