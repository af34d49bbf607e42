"""The landmark map (validation, YAML round trip) and the Cartesian measurement model y = (X·S)⁻¹·b."""

from __future__ import annotations

import numpy as np
import pytest

from lie_estimation import SE2, SE3, Bundle, Rn
from lie_estimation.sensors.cartesian import CartesianLandmarkModel, observe
from lie_estimation.sensors.landmarks import LandmarkMap


@pytest.fixture
def yaml():
    return pytest.importorskip("yaml")


# --- LandmarkMap ------------------------------------------------------------------------------------------------
def test_map_from_entries_mapping_and_pairs_agree() -> None:
    entries = [{"id": 3, "position": [2.0, 0.0]}, {"id": 7, "position": [2.0, 1.0]}]
    a = LandmarkMap(entries)
    b = LandmarkMap({3: (2.0, 0.0), 7: [2.0, 1.0]})
    c = LandmarkMap([(3, [2, 0]), (7, np.array([2.0, 1.0]))])
    assert a == b == c
    assert a.dim == 2 and len(a) == 2 and a.frame_id == "map"
    assert list(a) == [3, 7] and 7 in a and 4 not in a
    np.testing.assert_array_equal(a[7], [2.0, 1.0])
    assert a.get(3) == (2.0, 0.0) and a.get(99) is None
    with pytest.raises(KeyError, match="99"):
        a[99]


def test_map_is_read_only() -> None:
    m = LandmarkMap({1: (1.0, 2.0, 3.0)})
    with pytest.raises(ValueError):
        m.positions[0, 0] = 5.0
    p = m[1]
    p[0] = 5.0  # a copy: the map is unchanged
    assert m.get(1) == (1.0, 2.0, 3.0)


@pytest.mark.parametrize(
    "entries, message",
    [
        (
            [{"id": 1, "position": [0, 0]}, {"id": 1, "position": [1, 1]}],
            r"entry 1 .*duplicate id 1 \(first at entry 0\)",
        ),
        ([{"id": 1, "position": [0, 0]}, {"id": 2, "position": [1, 1, 1]}], r"entry 1 .*3 coordinates, the map has 2"),
        ([{"id": 1, "position": [0, 0, 0, 0]}], r"entry 0 .*2 or 3 coordinates"),
        ([{"id": "a", "position": [0, 0]}], r"entry 0 .*id must be an integer"),
        ([{"id": 1.5, "position": [0, 0]}], r"id must be an integer"),
        ([{"id": True, "position": [0, 0]}], r"id must be an integer"),
        ([{"id": -1, "position": [0, 0]}], r"outside 0\.\.4294967295"),
        ([{"id": 2**32, "position": [0, 0]}], r"outside"),
        ([{"id": 1, "position": [0, float("nan")]}], r"entry 0 .*finite"),
        ([{"id": 1, "position": ["x", 0]}], r"entry 0 .*list of numbers"),
        ([{"id": 1}], r"entry 0 .*missing 'position'"),
        ([{"position": [1, 2]}], r"missing 'id'"),
        ([5], r"entry 0 .*expected"),
        ([], r"no landmarks"),
    ],
)
def test_map_validation_names_the_offending_entry(entries: list, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        LandmarkMap(entries)


def test_empty_map_with_explicit_dimension() -> None:
    m = LandmarkMap([], dim=3)
    assert len(m) == 0 and m.dim == 3 and m.positions.shape == (0, 3)


def test_lookup_marks_unknown_ids() -> None:
    m = LandmarkMap({1: (1.0, 2.0), 5: (3.0, 4.0)})
    pos, known = m.lookup([5, 2, 1])
    np.testing.assert_array_equal(known, [True, False, True])
    np.testing.assert_array_equal(pos[[0, 2]], [[3.0, 4.0], [1.0, 2.0]])
    assert np.isnan(pos[1]).all()


def test_yaml_round_trip_is_exact(tmp_path, yaml) -> None:
    rng = np.random.default_rng(4)
    m = LandmarkMap({int(i): rng.normal(size=3) * 10 for i in rng.choice(10**6, size=20, replace=False)})
    path = tmp_path / "map.yaml"
    m.to_yaml(path)
    back = LandmarkMap.from_yaml(path)
    assert back == m  # floats survive bit for bit
    data = yaml.safe_load(path.read_text())
    assert data["frame_id"] == "map" and len(data["landmarks"]) == 20
    assert set(data["landmarks"][0]) == {"id", "position"}


def test_yaml_schema_file(tmp_path, yaml) -> None:
    path = tmp_path / "m.yaml"
    path.write_text("frame_id: map\nlandmarks:\n  - {id: 1, position: [2, 0]}\n  - id: 2\n    position: [2.0, -1.0]\n")
    m = LandmarkMap.from_yaml(path)
    assert m.ids.tolist() == [1, 2] and m.get(2) == (2.0, -1.0)


@pytest.mark.parametrize(
    "text, message",
    [
        ("frame_id: map\n", "missing 'landmarks'"),
        ("- 1\n- 2\n", "expected a mapping"),
        ("landmarks: {id: 1}\n", "must be a list"),
        ("frame_id: map\nlandmarks:\n  - {id: 1, position: [2, 0]}\n  - {id: 1, position: [3, 0]}\n", "duplicate id 1"),
        ("frame_id: [a]\nlandmarks:\n  - {id: 1, position: [2, 0]}\n", "frame_id"),
        ("landmarks: [\n", "not valid YAML"),
    ],
)
def test_yaml_errors_name_the_file(tmp_path, yaml, text: str, message: str) -> None:
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(ValueError, match=message) as info:
        LandmarkMap.from_yaml(path)
    assert "bad.yaml" in str(info.value)


def test_missing_yaml_file(tmp_path, yaml) -> None:
    with pytest.raises(FileNotFoundError, match="nope.yaml"):
        LandmarkMap.from_yaml(tmp_path / "nope.yaml")


# --- measurement model --------------------------------------------------------------------------------------------
def _numeric_jacobian(f, X, eps: float = 1e-6) -> np.ndarray:
    """Central differences on the local error: column i = (f(X ⊕ εe_i) - f(X ⊖ εe_i)) / 2ε."""
    cols = []
    for i in range(X.DoF):
        e = np.zeros(X.DoF)
        e[i] = eps
        cols.append((f(X.rplus(e)) - f(X.rplus(-e))) / (2 * eps))
    return np.stack(cols, axis=-1)


@pytest.mark.parametrize("G", [SE2, SE3])
@pytest.mark.parametrize("with_extrinsic", [False, True])
def test_observation_and_jacobian(G, with_extrinsic: bool) -> None:
    rng = np.random.default_rng(11)
    S = G.random(rng) if with_extrinsic else None
    model = CartesianLandmarkModel(extrinsic=S)
    for _ in range(5):
        X = G.random(rng)
        b = rng.normal(size=G.dim) * 3
        y, H = model.predict(X, b)
        # y is b in the sensor frame: mapping it back through X·S gives b
        XS = X if S is None else X @ S
        np.testing.assert_allclose(XS.act(y), b, atol=1e-12)
        np.testing.assert_allclose(y, np.linalg.solve(XS.matrix(), np.append(b, 1.0))[:-1], atol=1e-12)
        J = _numeric_jacobian(lambda Z: model.predict(Z, b)[0], X)
        assert H.shape == (G.dim, G.DoF)
        np.testing.assert_allclose(H, J, atol=1e-7)


def test_paper_se2_jacobian_form() -> None:
    """Paper section V-A: H = -[I, Rᵀ[1]x(b - t)] for y = X⁻¹·b in SE(2)."""
    X = SE2.from_xytheta(0.4, -1.2, 0.7)
    b = np.array([2.0, 1.0])
    _, H = observe(X, b)
    R = X.rotation.matrix()
    t = X.translation
    cross = np.array([[0.0, -1.0], [1.0, 0.0]])
    expected = -np.hstack([np.eye(2), (R.T @ cross @ (b - t))[:, None]])
    np.testing.assert_allclose(H, expected, atol=1e-14)


def test_batched_landmarks_match_one_by_one() -> None:
    rng = np.random.default_rng(2)
    X = SE3.random(rng)
    B = rng.normal(size=(6, 3))
    y, H = observe(X, B)
    assert y.shape == (6, 3) and H.shape == (6, 3, 6)
    for k in range(6):
        yk, Hk = observe(X, B[k])
        np.testing.assert_allclose(y[k], yk, atol=1e-14)
        np.testing.assert_allclose(H[k], Hk, atol=1e-14)


def test_bundle_state_puts_the_pose_jacobian_in_its_block() -> None:
    rng = np.random.default_rng(5)
    pose, bias = SE2.random(rng), Rn(rng.normal(size=3))
    b = np.array([1.0, -2.0])
    for block, X in ((0, Bundle(pose, bias)), (1, Bundle(bias, pose))):
        model = CartesianLandmarkModel(pose_block=block)
        y, H = model.predict(X, b)
        y0, H0 = observe(pose, b)
        np.testing.assert_allclose(y, y0, atol=1e-14)
        assert H.shape == (2, 6)
        cols = slice(0, 3) if block == 0 else slice(3, 6)
        other = slice(3, 6) if block == 0 else slice(0, 3)
        np.testing.assert_allclose(H[:, cols], H0, atol=1e-14)
        assert not H[:, other].any()
        np.testing.assert_allclose(H, _numeric_jacobian(lambda Z: model.predict(Z, b)[0], X), atol=1e-7)


def test_extrinsic_type_must_match_the_pose() -> None:
    with pytest.raises(TypeError, match="extrinsic"):
        CartesianLandmarkModel(extrinsic=SE3.identity()).predict(SE2.identity(), np.zeros(2))
    with pytest.raises(TypeError, match="single"):
        CartesianLandmarkModel(extrinsic=SE2.identity((2,)))
