"""The landmark map's file forms (block YAML, columnar YAML, .npz) give the same LandmarkMap as PyYAML's reading.

The fast readers (canonical block lines, flat columns) are checked against ``LandmarkMap.from_dict(yaml.safe_load
(text))``, the reference: same ids, same positions bit for bit, same frame. Anything they are not sure about
(YAML 1.1 octal, comments, flow keys in another order) goes to PyYAML, which the fallback tests check.
"""

from __future__ import annotations

import numpy as np
import pytest
import yaml

from lie_estimation.io import map_files as M
from lie_estimation.sensors.landmarks import LandmarkMap

from ros_player import REPO

BUNDLED = [REPO / "bags" / "se2_circle_map.yaml", REPO / "bags" / "se3_figure8_map.yaml"]


def _reference(path) -> LandmarkMap:
    """The map through the project's YAML loader (lie_estimation.io.yamlio), whatever the file's layout."""
    from lie_estimation.io.yamlio import Loader

    return LandmarkMap.from_dict(yaml.load(open(path).read(), Loader=Loader), source=str(path))


def _random_map(dim: int, n: int = 400, seed: int = 0) -> LandmarkMap:
    rng = np.random.default_rng(seed)
    ids = rng.choice(2**32 - 1, size=n, replace=False)
    pos = rng.normal(size=(n, dim)) * 10.0 ** rng.integers(-8, 9, size=(n, dim))
    pos[0, 0], pos[1, 0], pos[2, 0] = -0.0, 0.0, 1e20
    return LandmarkMap.from_arrays(ids, pos, frame_id="world_map")


@pytest.fixture
def no_pyyaml_parse(monkeypatch):
    """Makes a PyYAML document parse fail: proves a file was read by a fast path."""
    from lie_estimation.io import yamlio

    def refuse(*args, **kwargs):
        raise AssertionError("parsed with PyYAML")
    monkeypatch.setattr(M, "_loader", refuse)
    monkeypatch.setattr(yamlio, "load_yaml", refuse)


@pytest.mark.parametrize("dim", [2, 3])
def test_every_form_reads_back_the_same_map_as_pyyaml(tmp_path, dim):
    m = _random_map(dim)
    block, columnar, npz = tmp_path / "m.yaml", tmp_path / "c.yaml", tmp_path / "m.npz"
    m.to_yaml(block)
    m.to_yaml(columnar, columnar=True)
    m.to_npz(npz)
    # the one-line flow form of the bundled maps
    flow = tmp_path / "f.yaml"
    flow.write_text("# a comment line\nframe_id: world_map\nlandmarks:\n" + "".join(
        f"- {{id: {i}, position: [{', '.join(M.yaml_float(v) for v in p)}]}}\n"
        for i, p in zip(m.ids.tolist(), m.positions.tolist())))
    for path in (block, columnar, flow):
        assert _reference(path) == m, path
    for path in (block, columnar, flow, npz):
        got = LandmarkMap.from_file(path)
        assert got == m and got.frame_id == "world_map", path
        assert got.positions.tobytes() == m.positions.tobytes()  # -0.0 stays -0.0
        assert LandmarkMap.from_yaml(path) == m
        assert got.get(int(m.ids[5])) == tuple(m.positions[5].tolist())


def test_the_canonical_block_form_skips_pyyaml_and_the_columns_are_read_without_it(tmp_path, no_pyyaml_parse,
                                                                                     monkeypatch):
    m = _random_map(2, n=50)
    m.to_yaml(tmp_path / "m.yaml")
    assert LandmarkMap.from_yaml(tmp_path / "m.yaml") == m
    for path in BUNDLED:
        assert LandmarkMap.from_yaml(path).dim in (2, 3)
    # the columnar form: PyYAML sees only what is left once the two flow lists are cut out
    m.to_yaml(tmp_path / "c.yaml", columnar=True)
    from lie_estimation.io.yamlio import Loader

    monkeypatch.setattr(M, "_loader", lambda y: Loader)
    real_load = yaml.load
    texts = []
    yaml.load, saved = (lambda text, Loader: texts.append(text) or real_load(text, Loader=Loader)), yaml.load
    try:
        assert LandmarkMap.from_yaml(tmp_path / "c.yaml") == m
    finally:
        yaml.load = saved
    assert texts and all("ids" not in t and "positions" not in t for t in texts)


@pytest.mark.parametrize("path", BUNDLED)
def test_the_bundled_maps_read_as_pyyaml_reads_them(path):
    assert LandmarkMap.from_yaml(path) == _reference(path)


@pytest.mark.parametrize("text", [
    "frame_id: map\nids: [017, 2]\npositions: [1.0, 2.0, 3.0, 4.0]\n",        # 017 is octal 15 in YAML 1.1
    "frame_id: map\nids: [1, 2]\npositions: [1.0, 2.0, 3.0, 4.0]  # note\n",   # a comment
    "frame_id: map\nlandmarks:\n- {position: [1.0, 2.0], id: 3}\n",            # keys in another order
    "frame_id: map\nlandmarks:\n- {id: 3, position: [0x10, 2.0]}\n",           # hex: an int in YAML 1.1
    "frame_id: map\nlandmarks:\n- {id: 3, position: [1.0, 2.0]} # c\n",
    "landmarks:\n  - {id: 3, position: [1.0, 2.0]}\n",                         # indented entries
    "frame_id: map\nlandmarks:\n- id: 017\n  position: [1.0, 2.0]\n- id: 2\n  position: [1.0, 2.0]\n",
    "frame_id: map\nlandmarks:\n- {id: 3, position: [1.5e+3, 2.0]}\n- {id: 4, position: [-0.0, 2]}\n",
    "frame_id: map\nlandmarks:\n- {id: 3, position: [1e+05, 2.0]}\n",  # a str in YAML 1.1, that numpy reads
])
def test_what_the_fast_paths_are_unsure_of_is_read_by_pyyaml(tmp_path, text):
    path = tmp_path / "m.yaml"
    path.write_text(text)
    assert LandmarkMap.from_yaml(path) == _reference(path)


@pytest.mark.parametrize("text, message", [
    ("ids: [1, 2]\npositions: [1.0, 2.0, 3.0]\n", "2 ids need positions"),
    ("ids: [1, 1]\npositions: [1.0, 2.0, 3.0, 4.0]\n", "duplicate id 1"),
    ("ids: [1, -2]\npositions: [1.0, 2.0, 3.0, 4.0]\n", "outside 0..4294967295"),
    ("ids: [1, 2]\npositions: [1.0, 2.0, .nan, 4.0]\n", "must be finite"),
    ("ids: [1, 2]\npositions: [1.0, 2.0, x, 4.0]\n", "'positions' must be numbers"),
    ("ids: [1, 2.5]\npositions: [1.0, 2.0, 3.0, 4.0]\n", "'ids' must be integers"),
    ("ids: [1]\n", "missing 'positions'"),
    ("ids: [1]\npositions: [1.0, 2.0]\nlandmarks: []\n", "unexpected key(s) 'landmarks'"),
    ("frame_id: map\nlandmarks:\n- {id: 1, position: [1.0, 2.0]}\n- {id: 1, position: [3.0, 4.0]}\n",
     "duplicate id 1"),
    ("frame_id: map\nlandmarks:\n- {id: 1, position: [1.0, 2.0]}\n- {id: 2, position: [3.0, 4.0, 5.0]}\n",
     "position has 3 coordinates, the map has 2"),
])
def test_bad_maps_are_refused_with_the_file_and_the_entry(tmp_path, text, message):
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(ValueError) as err:
        LandmarkMap.from_yaml(path)
    assert message in str(err.value) and str(path) in str(err.value)


def test_bad_npz_files_are_refused(tmp_path):
    path = tmp_path / "m.npz"
    np.savez(path, ids=np.array([1, 2]))
    with pytest.raises(ValueError, match="missing array 'positions'"):
        LandmarkMap.from_file(path)
    np.savez(path, ids=np.array([1, 2], dtype=object), positions=np.zeros((2, 2)))
    with pytest.raises(ValueError, match=str(path)):  # a pickled array is never loaded
        LandmarkMap.from_file(path)
    path.write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="not a readable .npz"):
        LandmarkMap.from_file(path)
    with pytest.raises(FileNotFoundError, match="no such file"):
        LandmarkMap.from_file(tmp_path / "absent.npz")


def test_from_arrays_names_the_first_bad_entry_as_the_constructor_does():
    with pytest.raises(ValueError, match=r"entry 2 .*duplicate id 5 \(first at entry 0\)"):
        LandmarkMap.from_arrays([5, 6, 5], np.zeros((3, 2)))
    assert LandmarkMap.from_arrays([5, 6], [1.0, 2.0, 3.0, 4.0]) == LandmarkMap({5: (1.0, 2.0), 6: (3.0, 4.0)})

