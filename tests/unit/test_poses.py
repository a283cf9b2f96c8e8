"""Map frame and fragment poses: anchoring, components joined by later links, loop optimisation."""

from __future__ import annotations

import random

import numpy as np

from sgalign_client.geometry import invert, rotation_error_deg, yaw_transform
from sgalign_server.matching.poses import PoseConfig, PoseLink, solve_poses


def truth(n: int, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    poses = {f"f{i}": yaw_transform(float(rng.uniform(0, 2 * np.pi)), rng.uniform(-4, 4, 3)) for i in range(n)}
    poses["f0"] = np.eye(4)  # the first fragment anchors the map frame
    return poses


def link(T: dict[str, np.ndarray], a: str, b: str, noise: np.ndarray | None = None, weight: float = 1.0) -> PoseLink:
    T_b_from_a = invert(T[b]) @ T[a]
    return PoseLink(a, b, (noise if noise is not None else np.eye(4)) @ T_b_from_a, weight)


def test_chain_of_links_places_every_fragment_in_the_first_fragments_frame():
    T = truth(4)
    mp = solve_poses(list(T), [link(T, "f0", "f1"), link(T, "f2", "f1"), link(T, "f2", "f3")])
    assert mp.anchors == ("f0",)
    for f in T:
        assert mp.in_map_frame(f)
        np.testing.assert_allclose(mp.poses[f], T[f], atol=1e-9)


def test_unlinked_fragment_is_its_own_component_until_a_later_link_joins_it():
    T = truth(4, seed=1)
    frags = list(T)
    mp = solve_poses(frags, [link(T, "f0", "f1"), link(T, "f2", "f3")])
    assert mp.components == {"f0": 0, "f1": 0, "f2": 1, "f3": 1}
    assert mp.anchors == ("f0", "f2")
    np.testing.assert_allclose(mp.poses["f2"], np.eye(4))  # anchors its own component
    np.testing.assert_allclose(mp.poses["f3"], invert(T["f2"]) @ T["f3"], atol=1e-9)  # in f2's frame
    assert not mp.in_map_frame("f3")
    joined = solve_poses(frags, [link(T, "f0", "f1"), link(T, "f2", "f3"), link(T, "f3", "f1")])
    assert set(joined.components.values()) == {0}
    for f in frags:
        np.testing.assert_allclose(joined.poses[f], T[f], atol=1e-9)


def test_loop_optimisation_pulls_poses_back_from_a_bad_strongest_link():
    T = truth(6, seed=2)
    rng = np.random.default_rng(3)
    names = list(T)
    links = []
    for i in range(6):
        for j in range(i + 1, 6):
            noise = yaw_transform(float(rng.normal(0, 0.005)), rng.normal(0, 0.02, 3))
            links.append(link(T, names[i], names[j], noise))
    bad = yaw_transform(0.5, (1.0, 0.0, 0.0))
    links[0] = link(T, "f0", "f1", bad)  # wrong, and first among equals: the spanning tree uses it
    tree = solve_poses(names, links, PoseConfig(optimise=False))
    opt = solve_poses(names, links)
    assert opt.optimised == (0,)
    err = lambda mp, f: float(np.linalg.norm(mp.poses[f][:3, 3] - T[f][:3, 3]))  # noqa: E731
    assert err(tree, "f1") > 0.9
    assert rotation_error_deg(tree.poses["f1"][:3, :3], T["f1"][:3, :3]) > 25.0
    assert max(err(opt, f) for f in names) < 0.15  # the 14 good links (soft-L1) pull it back
    assert max(rotation_error_deg(opt.poses[f][:3, :3], T[f][:3, :3]) for f in names) < 5.0


def test_poses_do_not_depend_on_the_order_links_arrive_in():
    T = truth(5, seed=4)
    rng = np.random.default_rng(5)
    links = [link(T, a, b, yaw_transform(float(rng.normal(0, 0.01)), rng.normal(0, 0.03, 3)))
             for a, b in [("f0", "f1"), ("f1", "f2"), ("f2", "f3"), ("f3", "f4"), ("f4", "f0"), ("f1", "f3")]]
    first = solve_poses(list(T), links)
    shuffled = links[:]
    random.Random(7).shuffle(shuffled)
    second = solve_poses(list(T), shuffled)
    for f in T:
        np.testing.assert_allclose(first.poses[f], second.poses[f], atol=1e-9)


def test_links_to_unknown_fragments_and_self_links_are_ignored():
    T = truth(2)
    mp = solve_poses(["f0", "f1"], [link(T, "f0", "f1"), PoseLink("f0", "zz", np.eye(4)), PoseLink("f1", "f1", np.eye(4))])
    assert mp.links_used == 1
