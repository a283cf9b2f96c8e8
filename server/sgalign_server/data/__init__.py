"""Training and benchmark data: synthetic scenes, derived modalities, the sub-scan pair protocol.

- :mod:`.pairs`: :class:`ScenePair`, the value every benchmark, trainer and test shares.
- :mod:`.protocol`: ``make_subscan_pair``, ``make_negative_pair``, ``make_pairs``, ``set_seed``
  (region split, cropping, overlap, random transforms); :mod:`.regions` crops objects to regions.
- :mod:`.derive`: documented derivers (structure edges, referrals, captions, real text), built on
  the view-independent relations of :mod:`.spatial` and the colour names of :mod:`.colour_names`.
- :mod:`.synthetic`: ``generate_scene``, ``generate_scenes`` (furnished rooms from
  :mod:`.primitives`, scanned by :mod:`.scan_simulation`).
- :mod:`.predicted`: predicted-vs-ground-truth pairs (box IoU, Hungarian), perturbed layouts.
- :mod:`.pairs_dir`: ``load_pairs_dir`` / ``write_pairs_dir`` for pairs prepared elsewhere.
- :mod:`.splits`: fixed scene-level validation/test splits of the ScanNet scans.
"""
