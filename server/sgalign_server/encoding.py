"""The one interface between the service/benchmarks and whatever turns nodes into vectors."""

from __future__ import annotations

from typing import Protocol, Sequence, runtime_checkable

import numpy as np

from sgalign_client.fragment import Fragment


@runtime_checkable
class FragmentEncoder(Protocol):
    """Encodes every node of a fragment into one joint embedding space.

    ``version`` identifies the weights (stored with every embedding, so an index never mixes
    versions); ``dim`` is the embedding size.
    """

    name: str
    version: str
    dim: int

    def encode(self, fragment: Fragment) -> np.ndarray:
        """float32 (N, dim), L2-normalised, row i for ``fragment.nodes[i]``."""
        ...

    def encode_many(self, fragments: Sequence[Fragment]) -> list[np.ndarray]:
        """Several fragments at once (batching text across them where it helps)."""
        ...


def calibrated_threshold(encoder: FragmentEncoder) -> float | None:
    """The overlap threshold calibrated for ``encoder`` (``sgalign-server calibrate`` writes it into
    the checkpoint's meta), or None when it carries none."""
    meta = getattr(encoder, "meta", None) or {}
    value = getattr(encoder, "overlap_threshold", None) or meta.get("overlap_threshold")
    return float(value) if value is not None else None


def merge_verdict(encoder: FragmentEncoder):  # -> a matching.verdict.TreeVerdict or VerdictModel, or None
    """The learned merge verdict fitted for ``encoder`` (``sgalign-server fit-verdict`` writes it
    into the checkpoint's meta), or None when it carries none. One fitted on another model version
    (the checkpoint's weights replaced since) is not used."""
    from sgalign_server.matching.verdict import verdict_from_dict

    d = (getattr(encoder, "meta", None) or {}).get("merge_verdict")
    if not d:
        return None
    import logging

    try:
        model = verdict_from_dict(d)
    except (ValueError, KeyError, TypeError, AttributeError) as e:  # fitted by another version of this code
        logging.getLogger(__name__).warning("the merge verdict in the checkpoint cannot be used (%s): using the "
                                            "evidence verdict; refit it with `sgalign-server fit-verdict`", e)
        return None
    if model.model_version and model.model_version != encoder.version:
        logging.getLogger(__name__).warning("the merge verdict in the checkpoint was fitted for model %s, not %s: "
                                            "using the evidence verdict", model.model_version, encoder.version)
        return None
    return model
