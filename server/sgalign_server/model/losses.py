"""SGAligner++ losses: intra-modal contrastive (ICL), inter-modal alignment (IAL), uncertainty weighting.

For one source/reference pair with anchors (i, j):
- ICL (InfoNCE, temperature 0.1): the partner j must be the nearest of ALL other nodes of both
  graphs to i (the ranking the SGAligner MRR scores), and symmetrically for j.
- IAL: KL( softmax(joint sims / t) || softmax(modality-k sims / t) ) over reference candidates,
  computed from log-probabilities on both sides (SGAligner passed probabilities as the input of
  ``kl_div``, which expects log-probabilities).
- L = sum_i exp(-s_i) L_i + s_i over the terms present (Kendall et al. 2018), s_i learned.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F


def icl_loss(src: torch.Tensor, ref: torch.Tensor, anchors: torch.Tensor, temperature: float = 0.1,
             src_valid: torch.Tensor | None = None, ref_valid: torch.Tensor | None = None,
             extra: torch.Tensor | None = None, src_group: torch.Tensor | None = None,
             ref_group: torch.Tensor | None = None) -> torch.Tensor | None:
    """InfoNCE over all other nodes of both graphs, both directions.

    Args:
        src (Ns, D), ref (Nr, D): unit embeddings; anchors (A, 2) int64 (src row, ref row).
        src_valid (Ns,), ref_valid (Nr,): bool, nodes that take part (default all).
        extra (E, D): further negatives, e.g. nodes of other scenes in the batch (never partners).
        src_group (Ns,), ref_group (Nr,): int64 groups of interchangeable nodes (-1: none), e.g.
            identical meshes: a node of the target's group other than the target is no negative.
    Returns: a scalar, or None when no anchor is valid.
    """
    ns, nr = src.shape[0], ref.shape[0]
    sv = torch.ones(ns, dtype=torch.bool) if src_valid is None else src_valid
    rv = torch.ones(nr, dtype=torch.bool) if ref_valid is None else ref_valid
    if anchors.shape[0] == 0:
        return None
    keep = sv[anchors[:, 0]] & rv[anchors[:, 1]]
    a = anchors[keep]
    if a.shape[0] == 0:
        return None
    allv = torch.cat([src, ref], dim=0)  # (Ns+Nr, D)
    valid = torch.cat([sv, rv])  # (Ns+Nr,)
    q_rows = torch.cat([a[:, 0], ns + a[:, 1]])  # (2A,) queries: src anchors then ref anchors
    targets = torch.cat([ns + a[:, 1], a[:, 0]])  # (2A,) their partners
    logits = allv[q_rows] @ allv.T / temperature  # (2A, Ns+Nr)
    invalid = ~valid[None, :].expand_as(logits).clone()
    invalid[torch.arange(q_rows.shape[0]), q_rows] = True  # never the query itself
    if src_group is not None and ref_group is not None:
        group = torch.cat([src_group, ref_group])  # (Ns+Nr,)
        g = group[targets][:, None]  # (2A, 1) the partner's group
        twin = (group[None, :] == g) & (g >= 0)
        twin[torch.arange(q_rows.shape[0]), targets] = False  # the partner stays the target
        invalid |= twin
    logits = logits.masked_fill(invalid, float("-inf"))
    if extra is not None and extra.shape[0]:
        logits = torch.cat([logits, allv[q_rows] @ extra.T / temperature], dim=1)  # (2A, Ns+Nr+E)
    return F.cross_entropy(logits, targets)


def ial_loss(src_k: torch.Tensor, ref_k: torch.Tensor, src_j: torch.Tensor, ref_j: torch.Tensor, anchors: torch.Tensor,
             src_valid: torch.Tensor, ref_valid: torch.Tensor, temperature: float = 1.0) -> torch.Tensor | None:
    """KL(joint || modality k) of each anchor's similarity distribution over valid reference nodes."""
    if anchors.shape[0] == 0 or int(ref_valid.sum()) < 2:
        return None
    a = anchors[src_valid[anchors[:, 0]] & ref_valid[anchors[:, 1]]]
    if a.shape[0] == 0:
        return None
    cand = ref_valid.nonzero(as_tuple=True)[0]
    log_q = F.log_softmax(src_k[a[:, 0]] @ ref_k[cand].T / temperature, dim=1)  # (A, C)
    log_p = F.log_softmax(src_j[a[:, 0]] @ ref_j[cand].T / temperature, dim=1)  # (A, C)
    return F.kl_div(log_q, log_p, log_target=True, reduction="batchmean")


class UncertaintyWeighting(nn.Module):
    """Homoscedastic uncertainty weighting: sum_i exp(-s_i) L_i + s_i (terms that are None skipped)."""

    def __init__(self, names: list[str]):
        super().__init__()
        self.names = list(names)
        self.log_vars = nn.Parameter(torch.zeros(len(self.names)))

    def forward(self, terms: dict[str, torch.Tensor | None]) -> torch.Tensor:
        total = self.log_vars.new_zeros(())
        for i, name in enumerate(self.names):
            t = terms.get(name)
            if t is not None:
                total = total + torch.exp(-self.log_vars[i]) * t + self.log_vars[i]
        return total


def alignment_terms(out_src: dict, out_ref: dict, anchors: torch.Tensor, modalities: tuple[str, ...],
                    icl_t: float, ial_t: float, extra_joint: torch.Tensor | None = None,
                    cross: tuple[tuple[str, str], ...] = (), cross_fixed: bool = True,
                    twins: tuple[torch.Tensor, torch.Tensor] | None = None) -> dict[str, torch.Tensor | None]:
    """The loss terms of one pair from two model outputs ({'joint', 'phis', 'mask'}); ``extra_joint``
    (E, D) are joint embeddings of other scenes, extra negatives of the joint ICL.

    ``cross`` pairs of modalities (a, b) add a term ``icl_ab``: the ICL of one side's modality-a
    embeddings against the other side's modality-b ones, both ways round (src a vs ref b and src b
    vs ref a, averaged), with the modality-a embeddings held fixed (no gradient): modality b learns
    to land where a lands, and a is not pulled towards b. For ("P", "M") (scan to CAD) that matters:
    identical chairs share one CAD mesh but not one scan, and what tells their scans apart must
    stay in the P embedding. Without ``cross_fixed`` both modalities learn from the term.

    ``twins``: (src, ref) int64 (N,) mesh groups (-1: none; :func:`icl_loss`'s groups): identical
    meshes are then no negatives of each other in the M ICL and the ``cross`` terms."""
    terms: dict[str, torch.Tensor | None] = {
        "icl_joint": icl_loss(out_src["joint"], out_ref["joint"], anchors, icl_t,
                              out_src["mask"].any(1), out_ref["mask"].any(1), extra_joint),
    }
    for k, m in enumerate(modalities):
        sv, rv = out_src["mask"][:, k], out_ref["mask"][:, k]
        ps, pr = out_src["phis"][:, k], out_ref["phis"][:, k]
        groups = twins if twins is not None and m == "M" else (None, None)
        terms[f"icl_{m}"] = icl_loss(ps, pr, anchors, icl_t, sv, rv, None, *groups)
        terms[f"ial_{m}"] = ial_loss(ps, pr, out_src["joint"], out_ref["joint"], anchors, sv, rv, ial_t)
    for a, b in cross:
        ka, kb = modalities.index(a), modalities.index(b)
        a_src, a_ref = out_src["phis"][:, ka], out_ref["phis"][:, ka]
        if cross_fixed:
            a_src, a_ref = a_src.detach(), a_ref.detach()
        groups = twins if twins is not None else (None, None)
        parts = [icl_loss(a_src, out_ref["phis"][:, kb], anchors, icl_t, out_src["mask"][:, ka], out_ref["mask"][:, kb],
                          None, *groups),
                 icl_loss(out_src["phis"][:, kb], a_ref, anchors, icl_t, out_src["mask"][:, kb], out_ref["mask"][:, ka],
                          None, *groups)]
        parts = [t for t in parts if t is not None]
        terms[f"icl_{a}{b}"] = torch.stack(parts).mean() if parts else None
    return terms


def loss_names(modalities: tuple[str, ...]) -> list[str]:
    """The terms the uncertainty weighting weighs (the ``cross`` terms of :func:`alignment_terms` are not among them)."""
    return ["icl_joint"] + [f"{p}_{m}" for m in modalities for p in ("icl", "ial")]
