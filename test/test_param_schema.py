"""One parameter schema (issue 14): the filter's fields are written once (``lie_estimation.filter.params``) and the
replay's ``--params``, the node's parameters, ``config/localisation.yaml`` and ``docs/node.md`` all follow them.

The node's checks run here through :func:`localisation.params.validate` (what the node applies to every value once
rclpy has declared it), so no ROS context is needed; ``test_node.py`` covers the declaration itself.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import pytest

yaml = pytest.importorskip("yaml")
pytest.importorskip("rclpy")

from lie_estimation.filter.params import FilterParams, ParameterValueError, schema  # noqa: E402
from lie_estimation.io import yamlio  # noqa: E402
from lie_estimation.pipelines.params import ReplayParams  # noqa: E402
from localisation import param_specs  # noqa: E402
from localisation import params as node_params  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
MAP2 = REPO / "bags" / "se2_circle_map.yaml"
MAP3 = REPO / "bags" / "se3_figure8_map.yaml"
FILTER_FIELDS = [f.name for f in dataclasses.fields(FilterParams)]
NODE_FIELDS = [n for n in FILTER_FIELDS if n not in param_specs.NOT_NODE_PARAMETERS]
# where the node's default is not the library's in the node's form, and why (docs/node.md says so too)
# (initial_pose: the library's null, "auto where possible", is the node's [], no pose given: global_localisation decides)
NODE_DEFAULTS = {"mode": "se2",        # the library's None is "from the map"; a node's mode is declared
                 "imu_model": ""}      # a string parameter: the library's None (off) is the empty string


def test_every_filter_field_is_a_node_parameter_or_said_not_to_be():
    assert set(param_specs.NOT_NODE_PARAMETERS) <= set(FILTER_FIELDS)
    for name in NODE_FIELDS:
        spec = node_params.SPECS[name]
        field = schema()[name]
        assert spec.shared, name
        assert spec.description == field.doc, name
        assert spec.choices == field.choices, name
        assert (spec.low, spec.high) == (field.bounds or (None, None)), name
        expected = NODE_DEFAULTS.get(name, param_specs.node_form(field.default))
        assert spec.default == expected, name
    # and nothing else is marked as a FilterParams field
    assert sorted(s.name for s in node_params.PARAMETERS if s.shared) == sorted(NODE_FIELDS)


def test_every_filter_field_is_in_the_config_file_and_the_docs():
    config = yaml.safe_load((REPO / "config" / "localisation.yaml").read_text())["localisation"]["ros__parameters"]
    docs = (REPO / "docs" / "node.md").read_text()
    for name in NODE_FIELDS:
        assert config[name] == node_params.SPECS[name].default, name
        assert f"| `{name}` |" in docs, name
    section = docs[docs.index("## Parameters"):]
    for name in param_specs.NOT_NODE_PARAMETERS:  # said to be replay-only, in the node's parameter section
        assert f"`{name}`" in section, name


def test_every_filter_field_is_a_params_key_and_every_replay_field_is_checked():
    replay_fields = [f.name for f in dataclasses.fields(ReplayParams)]
    assert set(FILTER_FIELDS) <= set(replay_fields)
    assert sorted(ReplayParams.CHECK_ORDER) == sorted(replay_fields)  # a field missing here would go unchecked
    for name in replay_fields:
        assert ReplayParams.from_dict({name: schema(ReplayParams)[name].default}) == ReplayParams()


def _node_values(**overrides):
    values = node_params.defaults()
    values["landmark_map_file"] = str(MAP2)
    values.update(overrides)
    return values


CAMERA = dict(fu=484.5, fv=484.5, cu=320.0, cv=240.0)
# (field, the node's value, the same value in --params form, other node parameters it needs)
SAME_BAD_VALUE = [
    ("mode", "se4", "se4", {}),
    ("noise", "psd", "psd", {}),
    ("twist_covariance", [0.1] * 5, [0.1] * 5, {}),
    ("twist_variance_floor", [1.0] * 5 + [-1.0], [1.0] * 5 + [-1.0], {}),
    ("gate_probability", 0.0, 0.0, {}),
    ("lag", -2, -2, {}),  # an integer: rclpy's double range does not apply to it, the rule does
    ("initial_sigma", [0.1, -0.1, 0.1], [0.1, -0.1, 0.1], {}),
    ("initial_sigma", [0.1] * 6, [0.1] * 6, {}),  # 6 numbers in mode se2
    ("sensor_extrinsic", [0.0, 0.0], [0.0, 0.0], {}),
    ("sensor_extrinsic", [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 2.0], [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 2.0],
     {"mode": "se3", "landmark_map_file": str(MAP3)}),
    ("stereo_camera", [*CAMERA.values(), 0.0], {**CAMERA, "baseline": 0.0},
     {"mode": "se3", "landmark_map_file": str(MAP3), "landmark_model": "stereo"}),
    ("noise_adaptation", "kalman", "kalman", {}),
    ("noise_adaptation_window", 5, 5, {}),
    ("odometry_noise_scale", 0.0, 0.0, {}),
    ("landmark_noise_scale", -1.0, -1.0, {}),
    ("initial_pose", [1.0, 2.0], [1.0, 2.0], {}),
    ("initial_pose", [0.0, 0.0, math.inf], [0.0, 0.0, math.inf], {}),
]


@pytest.mark.parametrize("name, node_value, params_value, context", SAME_BAD_VALUE,
                         ids=[f"{c[0]}={c[1]!r}" for c in SAME_BAD_VALUE])
def test_the_node_and_params_refuse_a_bad_value_with_the_same_words(name, node_value, params_value, context):
    with pytest.raises(node_params.ParameterError) as node_err:
        node_params.validate(_node_values(**{**context, name: node_value}))
    assert node_err.value.name == name
    mode = context.get("mode", "se2")
    with pytest.raises(ParameterValueError) as params_err:
        ReplayParams(**{"mode": mode, name: params_value} if name != "mode" else {name: params_value})
    assert params_err.value.name == name
    expected = params_err.value.problem
    if name == "initial_pose":  # the node's form has no words: [] is the identity, there is no ground truth
        expected = expected.replace("'ground_truth' or 'identity' or 'auto' or ", "")  # auto: global_localisation
    assert node_err.value.problem == expected


def test_duplicate_keys_are_found_in_document_order_by_the_one_reader(tmp_path):
    text = "a:\n  b: 1\n  c: {d: 1, d: 2}\n  b: 3\nb: 1\nb: 2\n"
    dup = yamlio.first_duplicate_key(yamlio.compose(text))
    assert dup == yamlio.DuplicateKey("d", 3, 3)
    assert yamlio.first_duplicate_key(yamlio.compose("a: [{x: 1}, {y: 1, y: 2}]\n")) == ("y", 1, 1)
    assert yamlio.first_duplicate_key(yamlio.compose("a: 1\nb: 2\n")) is None
    # both readers report it: a --params file (YAMLInputError) and a node params file (ArgumentError)
    params = tmp_path / "p.yaml"
    params.write_text("lag: 0.5\nnoise: sample\nsensor_extrinsic: {x: 1, x: 2}\n")
    with pytest.raises(yamlio.YAMLInputError, match=r"line 3 \(key sensor_extrinsic\): duplicate key 'x'"):
        ReplayParams.from_yaml(params)
    ros = tmp_path / "r.yaml"
    ros.write_text("localisation:\n  ros__parameters:\n    lag: 0.5\n    landmarks: {ids: [1], ids: [2]}\n")
    with pytest.raises(node_params.ArgumentError, match=r"r.yaml:4: duplicate key 'ids' \(first on line 4\)"):
        node_params.check_ros_arguments(["node", "--ros-args", "--params-file", str(ros)])


def test_the_filter_part_of_replay_params_is_filter_params():
    p = ReplayParams(mode="se2", lag=1.5, odom_topic="/wheel", max_dt=0.5)
    f = p.filter_params()
    assert type(f) is FilterParams and f.lag == 1.5 and f.mode == "se2"
    assert not hasattr(f, "odom_topic") and not hasattr(f, "max_dt")
    with pytest.raises(ParameterValueError, match="^lag: "):
        FilterParams(lag=-1.0)
