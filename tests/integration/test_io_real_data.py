"""Every real file of each importer's kind under the shared data loads with zero errors, plus the
convert CLI and the spark_dsg export on real graphs. Skips (with the reason) without the data."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from shared_data import data_path
from sgalign_client.cli import main
from sgalign_client.io.dssg import load_3dssg_scan, load_3dssg_scans, load_3dssg_training_graphs, read_3dssg
from sgalign_client.io.fragment_file import read_fragment
from sgalign_client.io.matterport import load_matterport_house
from sgalign_client.io.registry import detect_format, load_inputs
from sgalign_client.io.rscan import RSCAN_DTYPE, load_3rscan_points, read_class_mapping
from sgalign_client.io.scannet import NYU40_CLASSES, load_scannet_layout, load_scannet_points
from sgalign_client.io.scannet_text import load_scannet_text

SPARK_FILES = ("apartment_dsg.json", "x8F5xyUWy9e_0_gt_partial_dsg_1447.json")


def test_every_scannet_layout_loads():
    files = sorted(data_path("scannet-layouts", "train").glob("*.json"))
    assert len(files) == 1201
    total = 0
    for f in files:
        frag = load_scannet_layout(f)
        assert frag.attributes["scan_id"] == f.stem and len(frag.nodes) > 0
        assert detect_format(f) == "scannet-layouts"
        total += len(frag.nodes)
    assert total > 30_000


def test_nyu40_names_match_the_scannet_label_map():
    rows = csv.DictReader(open(data_path("scannet-layouts", "scannetv2-labels.combined.tsv")), delimiter="\t")
    pairs = {(int(r["nyu40id"]), r["nyu40class"]) for r in rows if r["nyu40id"]}
    assert pairs and all(NYU40_CLASSES[i] == name for i, name in pairs)


def scannet_inputs():
    return (data_path("scannet-scene0000", "scene0000_00.npz"), data_path("scannet-layouts", "train", "scene0000_00.json"),
            data_path("scannet-text", "ScanRefer_filtered_train_sampled1000.json"),
            data_path("scannet-text", "nr3d_train_sampled1000.csv"))


def test_scannet_points_joined_with_layout_and_text():
    npz, layout, refer, nr3d = scannet_inputs()
    text = load_scannet_text(refer, nr3d)
    assert len(text) == 2000
    frag = load_scannet_points(npz, layout, text)
    raw = np.load(npz)
    assert len(frag.nodes) == 67 == len(np.unique(raw["object_id"][raw["object_id"] >= 0]))
    assert sum(n.points.shape[0] for n in frag.nodes) == int((raw["object_id"] >= 0).sum())
    lay = load_scannet_layout(layout)
    assert frag.node_ids == sorted(lay.node_ids, key=int)
    assert all(frag.node(n.id).box == n.box and frag.node(n.id).label == n.label for n in lay.nodes)
    described = {o for o in text.objects("scene0000_00")}
    assert {n.id for n in frag.nodes if n.caption or n.referrals} == described
    assert frag.modalities == {"P", "S", "T", "R"}
    assert frag.attributes["text_sources"] == "scanrefer,nr3d"


def test_every_3dssg_graph_loads():
    path = data_path("3dssg-subset", "relationships_validation.json")
    entries = read_3dssg(path)
    frags = load_3dssg_training_graphs(path)
    assert len(frags) == len(entries) == 548
    for e, f in zip(entries, frags):
        assert f.attributes["scan_id"] == e["scan"] and len(f.nodes) == len(e["objects"])
        assert all(n.caption for n in f.nodes) and f.attributes["derived"] == "T"
    assert sum(len(f.edges) for f in frags) > 10_000
    scans = load_3dssg_scans(path)
    assert len(scans) == 157
    for whole in scans:
        scan = whole.attributes["scan_id"]
        assert len(whole.nodes) == len({o for e in entries if e["scan"] == scan for o in e["objects"]})


@pytest.mark.parametrize("name", SPARK_FILES)
def test_spark_dsg_files_load_with_both_readers(name, tmp_path):
    spark_dsg = pytest.importorskip("spark_dsg")
    from sgalign_client.io.spark_dsg import load_spark_dsg

    path = data_path("spark-dsg", name)
    by_package = load_spark_dsg(path, use_package=True)
    by_json = load_spark_dsg(path, use_package=False)
    assert detect_format(path) == "spark-dsg"
    raw = json.loads(path.read_text())
    n_objects = sum(1 for n in raw["nodes"] if n["attributes"]["type"] == "ObjectNodeAttributes")
    assert len(by_package.nodes) == n_objects > 0
    assert by_package.replace(attributes={}) == by_json.replace(attributes={})
    assert int(by_package.attributes["places"]) == sum(1 for n in raw["nodes"] if n["layer"] == 3)
    # the same graph in the current layout (saved by the package) reads the same
    g = spark_dsg.DynamicSceneGraph.load(str(path))
    g.save(str(tmp_path / "current.json"), include_mesh=False)
    current = load_spark_dsg(tmp_path / "current.json", use_package=False)
    assert current.replace(attributes={}) == by_json.replace(attributes={})


def test_spark_dsg_export_round_trip_on_a_real_graph(tmp_path):
    spark_dsg = pytest.importorskip("spark_dsg")
    from sgalign_client.io.spark_dsg import export_spark_dsg, load_spark_dsg

    frag = load_spark_dsg(data_path("spark-dsg", SPARK_FILES[1]))
    npz, layout, refer, nr3d = scannet_inputs()
    for source in (frag, load_scannet_points(npz, layout, load_scannet_text(refer, nr3d))):
        out = export_spark_dsg(source, tmp_path / "export.json")
        g = spark_dsg.DynamicSceneGraph.load(str(out))
        assert g.get_layer(spark_dsg.DsgLayers.OBJECTS).num_nodes() == len(source.nodes)
        back = load_spark_dsg(out)
        assert back.node_ids == source.node_ids
        assert sorted((e.source, e.target, e.relation) for e in back.edges) == sorted((e.source, e.target, e.relation) for e in source.edges)
        for a, b in zip(source.nodes, back.nodes):
            np.testing.assert_allclose(b.box.center, a.box.center, atol=1e-5)
            assert (b.label, b.caption, b.referrals) == (a.label, a.caption, a.referrals)


def rscan_fixture_from_scannet(tmp_path, scan_id, object_ids):
    """A data.npy in SGAligner's 3RScan layout built from the real ScanNet points: ScanNet objects
    become the given 3RScan objectIds, globalIds from the class CSV (first class of each NYU40 id),
    red/green/blue a per-class label palette."""
    raw = np.load(data_path("scannet-scene0000", "scene0000_00.npz"))
    mapping_csv = data_path("3dssg-subset", "3rscan-v2-semantic-classes-mapping.csv")
    nyu_to_global: dict[int, int] = {}
    with open(mapping_csv, newline="") as f:
        for row in csv.reader(f):
            if row and row[0].isdigit() and row[2].isdigit():
                nyu_to_global.setdefault(int(row[2]), int(row[0]))
    scannet_ids = sorted(int(i) for i in np.unique(raw["object_id"]) if i >= 0)
    remap = {s: int(o) for s, o in zip(scannet_ids, object_ids)}
    arr = np.zeros(raw["xyz"].shape[0], RSCAN_DTYPE)
    arr["x"], arr["y"], arr["z"] = raw["xyz"].T
    arr["objectId"] = [remap.get(int(i), 0) for i in raw["object_id"]]
    arr["NYU40"] = raw["nyu40"]
    arr["globalId"] = [nyu_to_global.get(int(c), 0) for c in raw["nyu40"]]
    palette = (np.arange(256)[:, None] * np.array([37, 91, 151])) % 256
    arr["red"], arr["green"], arr["blue"] = palette[raw["nyu40"]].T
    folder = tmp_path / scan_id
    folder.mkdir()
    np.save(folder / "data.npy", arr)
    return folder / "data.npy", mapping_csv


def test_3rscan_layout_joined_with_real_3dssg_and_classes(tmp_path):
    rel = data_path("3dssg-subset", "relationships_validation.json")
    whole = load_3dssg_scan(rel)  # the first scan, all splits
    scan = whole.attributes["scan_id"]
    npy, mapping_csv = rscan_fixture_from_scannet(tmp_path, scan, whole.node_ids)
    frag = load_3rscan_points(npy, rel, class_mapping_csv=mapping_csv)
    assert frag.attributes["scan_id"] == scan and frag.node_ids == whole.node_ids
    assert all(n.colors is None for n in frag.nodes)  # label colours never become appearance
    names = set(read_class_mapping(mapping_csv).values())
    assert all(n.label in names for n in frag.nodes)
    assert sorted((e.source, e.target, e.relation) for e in frag.edges) == sorted((e.source, e.target, e.relation) for e in whole.edges)
    assert frag.modalities == {"P", "S"}


def test_convert_cli_round_trip_on_real_files(tmp_path, capsys):
    npz, layout, refer, nr3d = scannet_inputs()
    out = tmp_path / "scene0000_00.fragment.json"
    argv = ["convert", "--from", "scannet-points", str(npz), str(layout), str(refer), str(nr3d), "--out", str(out),
            "--map", "scannet", "--session", "scene0000_00"]
    assert main(argv) == 0
    assert capsys.readouterr().out.strip() == f"wrote {out}: 67 nodes, 0 edges, modalities P,S,T,R"
    expected = load_inputs("scannet-points", [npz, layout, refer, nr3d], map_id="scannet", session="scene0000_00")
    assert read_fragment(out) == expected  # exact, arrays included
    rel = data_path("3dssg-subset", "relationships_validation.json")
    assert main(["convert", "--from", "3dssg", str(rel), "--out", str(tmp_path / "g.json")]) == 0
    assert "(derived: T)" in capsys.readouterr().out
    for name in SPARK_FILES:
        assert main(["convert", "--from", "spark-dsg", str(data_path("spark-dsg", name)), "--out", str(tmp_path / "s.json")]) == 0
        assert read_fragment(tmp_path / "s.json").attributes["dataset"] == "spark-dsg"


def test_every_matterport_house_loads():
    files = sorted(data_path("spark-dsg").glob("*.house"))
    assert len(files) == 3
    for f in files:
        header = next(line.split() for line in f.read_text().splitlines() if line.startswith("H "))
        frag = load_matterport_house(f)
        assert len(frag.nodes) == int(header[8]) > 0  # the header's object count
        assert int(frag.attributes["regions"]) == int(header[10])
