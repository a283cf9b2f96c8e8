"""The weights shipped in the package: they load by default, carry their version, reproduce the
recorded check-set figures and keep the joint embedding invariant to a rigid yaw + translation.

The check figures are recomputed in a child process with PYTHONHASHSEED=0, the hash seed the
trainer records them under: the data derivers iterate over string sets, so their referrals (and
the figures) follow the process hash seed.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from sgalign_client.geometry import transform_fragment, yaw_transform
from sgalign_server.model.encoder import load_encoder, shipped_weights_path

WEIGHTS = shipped_weights_path()
RECORD = WEIGHTS.with_suffix(".json")

pytestmark = pytest.mark.skipif(not WEIGHTS.exists(), reason=f"no shipped weights at {WEIGHTS}")

_CHILD = """
import json, sys
from pathlib import Path
import torch
torch.set_num_threads(1)
from sgalign_server.model.encoder import load_encoder
from sgalign_server.train import check_figures, check_pairs
sets = check_pairs(Path(sys.argv[1]))
print(json.dumps(check_figures(load_encoder(), sets)))
"""


@pytest.fixture(scope="module")
def encoder():
    return load_encoder()


@pytest.fixture(scope="module")
def record() -> dict:
    return json.loads(RECORD.read_text())


@pytest.fixture(scope="module")
def figures() -> dict:
    from shared_data import DATA

    env = dict(os.environ, PYTHONHASHSEED="0")
    out = subprocess.run([sys.executable, "-c", _CHILD, str(DATA)], env=env, capture_output=True, text=True,
                         timeout=600, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_shipped_weights_load_by_default_with_their_version(encoder, record):
    assert encoder.version == record["version"] == record["content_hash"][:16]
    assert encoder.name == "sgaligner++" and encoder.dim == 512
    assert WEIGHTS.stat().st_size < 16 * 2**20  # a few MB


def test_shipped_weights_carry_a_merge_verdict_for_their_version_and_the_server_uses_it(encoder, record):
    from sgalign_server.encoding import merge_verdict
    from sgalign_server.matching.verdict import TreeVerdict
    from sgalign_server.service.app import merge_config_of

    verdict = merge_verdict(encoder)
    assert verdict is not None and verdict.model_version == encoder.version
    assert record["merge_verdict"]["threshold"] == verdict.threshold
    assert record["merge_verdict"]["min_verified"] == verdict.min_verified
    assert record["merge_verdict"]["command"].startswith("PYTHONHASHSEED=0 sgalign-server fit-verdict")
    assert merge_config_of(encoder).verify.verdict == verdict
    # boosted trees since session 21; the summary names them, the checkpoint's meta holds them
    assert isinstance(verdict, TreeVerdict) and record["merge_verdict"]["kind"] == "boosted trees"
    assert record["merge_verdict"]["trees"] == f"{len(verdict.value)} trees, in the checkpoint's meta"
    assert record["merge_verdict"]["held_out_log_loss"]["trees"] < record["merge_verdict"]["held_out_log_loss"]["logistic"]


@pytest.mark.parametrize("name", ["synthetic", "scannet-layouts"])
def test_shipped_weights_reproduce_the_recorded_figures(figures, record, name):
    if name == "scannet-layouts":
        from shared_data import data_path

        data_path("scannet-layouts", "train")
    expected = record["check_set"]["figures"][name]
    got = figures[name]
    tol = record["check_set"]["tolerance"]
    assert got["anchors"] == expected["anchors"] and got["pairs"] == expected["pairs"]
    assert abs(got["mrr"] - expected["mrr"]) <= tol
    assert abs(got["hits@1"] - expected["hits@1"]) <= tol


def test_shipped_joint_embedding_is_invariant_to_yaw_and_translation(encoder):
    from sgalign_server.train import CHECK_SET, _synthetic, derived_pairs

    c = CHECK_SET["synthetic"]
    f = derived_pairs(_synthetic(c["scenes"], c["scene_seed"]), 1, c["pair_seed"])[0].source
    e = encoder.encode(f)
    rng = np.random.default_rng(3)
    for _ in range(2):
        T = yaw_transform(float(rng.uniform(0, 2 * np.pi)), rng.uniform(-5, 5, 3))
        moved = encoder.encode(transform_fragment(T, f))
        assert float((e * moved).sum(axis=1).min()) >= 0.99


def test_warm_up_runs_once_on_a_fresh_encoder_and_leaves_no_trace():
    """The server warms a freshly loaded encoder (torch's and the text model's lazy set-up) before
    its first request: afterwards the caches are as empty as before, so the embeddings of a real
    fragment are those of an encoder that was never warmed, to the bit."""
    from sgalign_server.data.synthetic import generate_scene

    fragment = generate_scene(7, n_objects=(6, 8))
    cold = load_encoder()
    want = cold.encode(fragment)
    warmed = load_encoder()
    assert warmed.warm_up()
    assert len(warmed.text) == 0 and len(warmed.mesh_cache) == 0
    np.testing.assert_array_equal(warmed.encode(fragment), want)
    assert not warmed.warm_up()  # it has encoded: its caches are not emptied under it
    assert len(warmed.text) > 0
