"""The parameter file and the node schemas (docs/parameters.md): every node schema's fields are
settings or listed, no node declares a name twice, the shipped file is valid and read as before,
a bad file or sweep key is one line, and docs/parameters.md's tables are generated."""

from __future__ import annotations

from pathlib import Path

import pytest
from v2x_estimator.core.estimator import EstimatorParams
from v2x_msgs_py.core import schema
from v2x_msgs_py.core.schema import Kind
from v2x_msgs_py.errors import SettingError
from v2x_msgs_py.types import SystemConfig
from v2x_tracker.core.tracker import TrackerParams

from v2x_bringup import paramfile

ROOT = Path(__file__).resolve().parents[2]
CONFIG = ROOT / "config" / "intersection.yaml"


#: Fields of each schema that are no setting (set by code only). A field added to a schema
#: without setting() metadata fails here: give it metadata (then it is a parameter) or list it.
INTERNAL: dict[str, list[str]] = {
    "SystemConfig": [],
    "StampPolicy": [],
    "EstimatorParams": [],
    "EstimatorNodeSettings": [],
    "TrackerParams": ["per_exchange_covariance_m2", "prior_stamp_ns"],
    "TrackerNodeSettings": [],
    "ChannelSimSettings": [],
    "RecorderSettings": [],
    "PlayerSettings": [],
}


def _all_schemas() -> list[type]:
    out: list[type] = []
    for schemas in paramfile.NODE_SCHEMAS.values():
        out += [c for c in schemas if c not in out]
    return out


@pytest.mark.parametrize("cls", _all_schemas(), ids=lambda c: c.__name__)
def test_every_field_of_a_node_schema_is_a_setting_or_listed(cls: type) -> None:
    assert schema.internal_fields(cls) == INTERNAL[cls.__name__]
    for item in schema.settings_of(cls).values():
        assert item.spec.description and (item.kind in (Kind.BOOL, Kind.STR, Kind.STRS) or item.spec.unit), item
        if item.spec.ros:  # the node's default is a valid value, and a parameter can hold it
            core = schema.check(item, item.file_default())
            assert schema.to_file(item, core) is not None, item


def test_node_schemas_share_no_parameter_name() -> None:
    for node, schemas in paramfile.NODE_SCHEMAS.items():
        names = [n for c in schemas for n, it in schema.by_file_name(c).items() if it.spec.ros]
        assert len(names) == len(set(names)), node


def test_library_defaults_are_unchanged_by_the_schema() -> None:
    """The metadata carries the same defaults the dataclasses had (behaviour unchanged)."""
    assert SystemConfig() == SystemConfig(5.9e9, 60e3, 288, 12, 10.0, -174.0, 8.0, 2, 4)
    p = EstimatorParams()
    assert (p.mode, p.max_paths, p.glrt_threshold, p.noise_variance_w, p.lm_stall_tolerance) == ("ml", 6, 25.0, None,
                                                                                                   0.0)  # fmt: skip
    t = schema.settings_of(TrackerParams)
    assert (t["identification"].default, t["identification"].file_default()) == ("earliest", "gated")
    assert (t["prior"].default, t["prior"].file_default()) == ("parameters", "first-fix")


# --------------------------------------------------------------------------- parameter files
def test_the_shipped_parameter_file_is_valid_and_read_as_before() -> None:
    data = paramfile.load(CONFIG)
    assert set(data) == {"channel_sim", "estimator_ul", "estimator_dl", "tracker", "recorder"}
    est = paramfile.values(CONFIG, "estimator_ul", EstimatorParams, exclude_groups=("geometry",))
    assert est == {"mode": "ml", "max_paths": 6, "glrt_threshold": 25.0}
    trk = paramfile.values(CONFIG, "tracker", TrackerParams, groups=("motion", "gate"))
    assert trk == {"sigma_a_mps2": 0.1, "predict_step_s": 0.01, "gate_probability": 0.99, "gate_selection": "earliest",
                   "gate_aliases": True}


@pytest.mark.parametrize(
    ("text", "words"),
    [
        ("tracker:\n  ros__parameters:\n    sigma_a_mps2: -1.0\n", "x.yaml: tracker.sigma_a_mps2=-1.0 is outside"),
        ("tracker:\n  ros__parameters:\n    sigma_a: 1.0\n", "did you mean sigma_a_mps2"),
        ("trackr:\n  ros__parameters: {}\n", "section 'trackr' is no node of the graph"),
        ("tracker:\n  sigma_a_mps2: 1.0\n", "exactly 'ros__parameters"),
        ("tracker: [1, 2\n", "not valid YAML at line 2"),
        ("- 1\n", "holds a list"),
        ("tracker:\n  ros__parameters:\n    use_sim_time: 1\n", "use_sim_time=1 must be true or false"),
    ],
)
def test_a_bad_parameter_file_is_one_line(tmp_path: Path, text: str, words: str) -> None:
    path = tmp_path / "x.yaml"
    path.write_text(text)
    with pytest.raises(SettingError, match=None) as exc:
        paramfile.load(path)
    assert words in str(exc.value) and "\n" not in str(exc.value), str(exc.value)


def test_a_sweep_key_is_checked_by_the_schema() -> None:
    assert paramfile.check_setting("tracker.sigma_a_mps2", 1) == 1.0
    assert paramfile.check_setting("estimator_dl.rsu_rpy_rad", [0, 0, 1]) == (0.0, 0.0, 1.0)
    for key, value, words in (("tracker.sigma_a_mps2", "x", "grid.yaml: tracker.sigma_a_mps2='x'"),
                              ("trackerx.a", 1, "node one of"), ("tracker", 1, "<node>.<setting>"),
                              ("channel_sim.seed", 1.5, "integer")):  # fmt: skip
        with pytest.raises(SettingError) as exc:
            paramfile.check_setting(key, value, source="grid.yaml")
        assert words in str(exc.value), str(exc.value)


def test_docs_tables_are_generated_from_the_schemas() -> None:
    doc = (ROOT / "docs" / "parameters.md").read_text()
    begin, end = "<!-- BEGIN GENERATED TABLES -->\n", "<!-- END GENERATED TABLES -->"
    assert doc[doc.index(begin) + len(begin) : doc.index(end)].strip() == paramfile.markdown_tables().strip(), (
        "docs/parameters.md is out of date: regenerate its tables with `python -m v2x_bringup.paramfile`"
    )
