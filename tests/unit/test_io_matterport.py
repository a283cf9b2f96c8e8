"""Matterport3D .house object lists: oriented boxes to gravity-aligned boxes, categories, regions."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sgalign_client.fragment import ValidationError
from sgalign_client.io.matterport import load_matterport_house

HOUSE = """ASCII 1.1
H  -  -  0 0 0 0 0 3 2 1 0  1  0 0 0 0 0 -5 -5 0  5 5 3  0 0 0 0 0
C  0  3 kitchen#cabinet  7 cabinet  0 0 0 0 0
C  1  5 chair  3 chair  0 0 0 0 0
R  0 0  0 0  k  0 0 0  -5 -5 0  5 5 3  3  0 0 0 0
O  0 0 0  1 2 0.5  0 0 1  0 1 0  0.5 0.25 0.1  0 0 0 0 0 0 0 0
O  1 0 1  -1 -1 0.4  0.7071068 0.7071068 0  -0.7071068 0.7071068 0  0.3 0.2 0.4  0 0 0 0 0 0 0 0
O  2 1 -1  0 0 1  1 0 0  0 0.7071068 0.7071068  0.5 0.5 0.5  0 0 0 0 0 0 0 0
"""


@pytest.fixture
def house(tmp_path):
    path = tmp_path / "abc.house"
    path.write_text(HOUSE)
    return path


def test_objects(house):
    frag = load_matterport_house(house)
    assert frag.node_ids == ["0", "1", "2"] and frag.attributes["house"] == "abc"
    cab = frag.node("0")
    assert cab.label == "kitchen cabinet" and cab.attributes == {"region": "0", "region_label": "k", "mpcat40": "cabinet"}
    # axes (0,0,1) vertical (half 0.5) and (0,1,0) horizontal (half 0.25): size (0.5, 0.2, 1.0), yaw 90 degrees
    np.testing.assert_allclose(cab.box.center, [1, 2, 0.5])
    np.testing.assert_allclose(cab.box.size, [0.5, 0.2, 1.0])
    assert math.isclose(cab.box.yaw, math.pi / 2)
    chair = frag.node("1")
    np.testing.assert_allclose(chair.box.size, [0.6, 0.4, 0.8], atol=1e-6)
    assert math.isclose(chair.box.yaw, math.pi / 4, abs_tol=1e-6)
    tilted = frag.node("2")  # no vertical axis: the box of the rotated corners
    assert tilted.label is None and tilted.attributes["region_label"] == "-"
    assert tilted.box.yaw == 0.0 and tilted.box.size[0] == pytest.approx(1.0)
    assert tilted.box.size[2] == pytest.approx(2 * 0.5 * math.sqrt(2), rel=1e-5)
    assert frag.modalities == {"S"}


def test_region_filter_and_bad_files(house, tmp_path):
    assert load_matterport_house(house, region=0).node_ids == ["0", "1"]
    (tmp_path / "x.house").write_text("hello\n")
    with pytest.raises(ValidationError, match="ASCII"):
        load_matterport_house(tmp_path / "x.house")
    (tmp_path / "y.house").write_text("ASCII 1.1\nO 0 0 0 1 2\n")
    with pytest.raises(ValidationError, match="line 2"):
        load_matterport_house(tmp_path / "y.house")
