"""Node parameters from a schema (v2x_msgs_py.params; docs/parameters.md): descriptors carry
type, unit, range and read-only; overrides are checked and coerced; reading back gives the
same dataclass."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from rcl_interfaces.msg import ParameterType
from rclpy.node import Node
from rclpy.parameter import Parameter
from v2x_msgs_py.errors import SettingError
from v2x_msgs_py.params import declare_settings, read_settings
from v2x_msgs_py.types import SystemConfig
from v2x_tracker.core.tracker import TrackerParams


def test_declare_describe_and_read_back(ros_context: Any) -> None:
    overrides = [Parameter("n_z", value=3), Parameter("tx_power_dbm", value=20), Parameter("sigma_a_mps2", value=0.5),
                 Parameter("prior", value="parameters"), Parameter("prior_covariance_diag", value=[2.0, 2.0, 1.0, 1.0]),
                 Parameter("spacing_x_m", value=0.0)]  # fmt: skip
    node = Node("params_test", context=ros_context, parameter_overrides=overrides)
    try:
        cfg, trk = declare_settings(node, SystemConfig, TrackerParams)
        assert cfg == SystemConfig(n_z=3, tx_power_dbm=20.0) and cfg.spacing_x_m is None
        assert trk.sigma_a_mps2 == 0.5 and trk.identification == "gated"  # the node default
        np.testing.assert_array_equal(trk.prior_covariance, np.diag([2.0, 2.0, 1.0, 1.0]))
        assert read_settings(node, SystemConfig) == cfg
        back = read_settings(node, TrackerParams)
        assert back.sigma_a_mps2 == trk.sigma_a_mps2 and back.prior == "parameters"
        np.testing.assert_array_equal(back.prior_mean, trk.prior_mean)
        d = node.describe_parameter("sigma_a_mps2")
        assert d.type == ParameterType.PARAMETER_DOUBLE and d.read_only
        assert "[m/s^2]" in d.description and d.floating_point_range[0].from_value == pytest.approx(1e-6)
        assert node.describe_parameter("n_z").integer_range[0].to_value == 256
        assert node.get_parameter("tx_power_dbm").value == 20.0  # an integer given for a float
        assert "one of" in node.describe_parameter("prior").additional_constraints
    finally:
        node.destroy_node()


@pytest.mark.parametrize(("name", "value", "words"), [
    ("n_z", 0, "parameter n_z=0 is outside [1, 256]"),
    ("carrier_hz", "fast", "parameter carrier_hz='fast' must be a number [Hz]"),
    ("no_such", 1, "parameter no_such=1 is not a setting"),
])  # fmt: skip
def test_a_bad_override_is_one_error_before_any_declaration(ros_context: Any, name: str, value: Any,
                                                            words: str) -> None:
    node = Node("params_bad", context=ros_context, parameter_overrides=[Parameter(name, value=value)])
    try:
        with pytest.raises(SettingError) as exc:
            declare_settings(node, SystemConfig)
        assert str(exc.value) == words or str(exc.value).startswith(words), str(exc.value)
    finally:
        node.destroy_node()
