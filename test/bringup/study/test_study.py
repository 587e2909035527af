"""The Monte Carlo study: outputs, cache/resume, and the MSE benchmark covariances."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from matplotlib.image import imread
from v2x_bringup.study.core.study import METHODS, mse_covariances, prior_for_run
from v2x_bringup.study.study import main

FILES = (
    "fig_rmse_methods.png",
    "fig_range_rmse_gating.png",
    "fig_cdf_gating.png",
    "rmse_methods.csv",
    "range_rmse_gating.csv",
    "cdf_gating.csv",
    "summary.json",
    "report.md",
)


def test_three_run_study_writes_every_output_and_is_the_same_serial_and_resumed(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "study"
    args = ["--runs", "3", "--max-exchanges", "12", "--workers", "2", "--out", str(out)]
    assert main(args) == 0
    for name in FILES:
        assert (out / name).is_file(), name
    for png in FILES[:3]:
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert imread(out / png).ndim == 3
    summary = json.loads((out / "summary.json").read_text())
    assert summary["runs"] == 3 and summary["exchanges"] == 12
    for m in METHODS:
        for ident in ("earliest", "gated"):
            assert f"{m}/{ident}" in summary["methods"]
    header = (out / "rmse_methods.csv").read_text().splitlines()[0].split(",")
    assert header == ["y_m", *METHODS, "default", "pcrb_los", "pcrb_scene", "pcrb_free"]
    report = (out / "report.md").read_text()
    assert "| EECLB-LOS | gated |" in report and "| default (shipped) | gated |" in report
    assert "RMSE / PCRB" in report
    # the default row has the keys of every other method and is named in summary.json
    assert summary["default_method"] == "default"
    assert set(summary["methods"]["default"]) == set(summary["methods"]["eeclb-nlos/gated"])
    assert summary["snapshot_keys"]["gated"] == "default"
    assert set(summary["pcrb_m"]) == {"los", "scene", "free"} and len(summary["pcrb_m"]["scene"]) == 12
    cached = sorted((out / "cache").glob("run_*.npz"))
    assert len(cached) == 3
    capsys.readouterr()
    # the same study serial in this process (no cache), then resumed from the cache: the
    # numbers of the 2-worker LocalCluster, bit for bit
    for extra in (["--workers", "0", "--no-cache"], ["--workers", "0"]):
        assert main([*args, *extra]) == 0
        again = json.loads((out / "summary.json").read_text())
        for key, entry in summary["methods"].items():  # as JSON text: NaN equals NaN
            assert json.dumps(again["methods"][key], sort_keys=True) == json.dumps(entry, sort_keys=True), key


def test_mse_covariances_closed_form() -> None:
    rng = np.random.default_rng(5)
    truth = rng.normal(size=(4, 3, 2))
    err = rng.normal(size=(4, 3, 2))
    fix = truth + err
    fix[0, 1] = np.nan  # run 0 had no fix at exchange 1
    r_k, r_fixed = mse_covariances(fix, truth)
    floor = 1e-6 * np.eye(2)
    e1 = err[1:, 1]
    np.testing.assert_allclose(r_k[1], e1.T @ e1 / 3 + floor, rtol=1e-12)
    e0 = err[:, 0]
    np.testing.assert_allclose(r_k[0], e0.T @ e0 / 4 + floor, rtol=1e-12)
    ok = np.isfinite(fix[..., 0])
    e_all = err[ok]
    np.testing.assert_allclose(r_fixed, e_all.T @ e_all / ok.sum() + floor, rtol=1e-12)


def test_prior_draw_is_deterministic_and_has_p0_spread() -> None:
    m1, p = prior_for_run([0.0, 0.0, 0.0, 0.0], 4)
    m2, _ = prior_for_run([0.0, 0.0, 0.0, 0.0], 4)
    np.testing.assert_array_equal(m1, m2)
    np.testing.assert_array_equal(p, np.eye(4))
    draws = np.array([prior_for_run([0, 0, 0, 0], s)[0] for s in range(2000)])
    # sample variance of 2000 N(0, 1) draws: within +-0.15 with overwhelming probability
    assert np.all(np.abs(draws.var(axis=0) - 1.0) < 0.15)


def test_study_takes_every_estimator_setting_but_the_heights_from_a_parameter_file(tmp_path: Path) -> None:
    """`v2x-study --params FILE` reads the estimator_ul, estimator_dl and tracker sections: every
    EstimatorParams field except the heights (which come from the scene), per link, the
    tracker's motion and gate settings (list values as tuples); node-only keys are ignored."""
    from v2x_bringup.study import load_params

    f = tmp_path / "p.yaml"
    f.write_text(
        "estimator_ul:\n  ros__parameters:\n    mode: sa-cpd\n    lm_stall_tolerance: 0.0\n"
        "    rsu_height_m: 99.0\n    link: ul\n"
        "estimator_dl:\n  ros__parameters:\n    link: dl\n    joint_dl: true\n    ul_paths_timeout_s: 2.0\n"
        "tracker:\n  ros__parameters:\n    sigma_a_mps2: 2.5\n    gate_floor_std: [1.0, 0.1, 0.2]\n"
        "    covariance_mode: fixed\n"
    )
    got = load_params(f)
    assert got["estimator"] == {"mode": "sa-cpd", "lm_stall_tolerance": 0.0}
    assert got["estimator_dl"] == {"joint_dl": True}
    assert got["tracker"] == {"sigma_a_mps2": 2.5, "gate_floor_std": (1.0, 0.1, 0.2)}
    # the default row takes the whole tracker section but the node-only settings
    assert got["default_tracker"] == {"sigma_a_mps2": 2.5, "gate_floor_std": (1.0, 0.1, 0.2),
                                      "covariance_mode": "fixed"}
    assert load_params(None) == {"estimator": {}, "estimator_dl": {}, "tracker": {}, "default_tracker": {}}


def test_default_row_runs_the_shipped_tracker_section_with_the_study_prior() -> None:
    """config/intersection.yaml's tracker section -> the default row's TrackerParams: its
    covariance mode, gate rule and re-initialisation, the study's prior instead of first-fix."""
    from v2x_bringup.study import load_params
    from v2x_bringup.study.core.study import StudyConfig, default_params
    from v2x_channel_sim.core.scene import default_scene

    params = load_params(Path(__file__).resolve().parents[3] / "config" / "intersection.yaml")
    cfg = StudyConfig(runs=1, **params)
    prior = prior_for_run([1.6, -70.0, 0.0, 14.0], 1)
    p = default_params(cfg, default_scene(), prior)
    sec = params["default_tracker"]
    assert (p.covariance_mode, p.identification, p.gate_selection) == (
        sec["covariance_mode"], sec["identification"], sec["gate_selection"])
    assert p.reinit_after_misses == sec["reinit_after_misses"] and p.prior == "parameters"
    np.testing.assert_array_equal(p.prior_mean, prior[0])


def test_an_interrupted_cache_write_stays_an_interrupt_and_leaves_no_file(tmp_path: Path, monkeypatch: Any) -> None:
    """A SIGINT during np.savez: zipfile's cleanup raises ValueError while the KeyboardInterrupt is
    handled; the cache write re-raises the interrupt (the CLIs exit 130) and leaves no file."""
    from v2x_bringup.study.core import study as core

    def interrupted_savez(file: Any, **arrays: Any) -> None:
        Path(file).write_bytes(b"PK partial")
        try:
            raise KeyboardInterrupt("SIGINT")
        except KeyboardInterrupt:
            raise ValueError("Can't close the ZIP file while there is an open writing handle on it.") from None

    monkeypatch.setattr(core.np, "savez", interrupted_savez)
    target = tmp_path / "run.npz"
    with pytest.raises(KeyboardInterrupt):
        core._save_npz(target, {"a": np.zeros(3)})
    assert list(tmp_path.iterdir()) == []


def test_the_interrupt_message_counts_the_runs_that_resume(tmp_path: Path) -> None:
    """v2x-study / v2x-sweep on SIGINT: how many of the runs' pass-1 results are cached (whole
    files at the engine's cache paths), not a promise that some are."""
    from v2x_bringup.study.core.engine import StudyJob, cache_paths, interrupted_message
    from v2x_bringup.study.core.study import StudyConfig
    from v2x_channel_sim.core.scene import default_scene

    job = StudyJob(default_scene(), StudyConfig(runs=3, seed=5))
    assert "nothing is cached (--no-cache)" in interrupted_message("v2x-study", None, [job])
    cache = tmp_path / "cache"
    msg = interrupted_message("v2x-study", cache, [job])  # no directory yet: nothing finished
    assert msg.startswith("v2x-study: interrupted before any of the 3 runs finished")
    cache.mkdir()
    p1, p2 = cache_paths(cache, job)
    p1[1].write_bytes(b"PK")
    p2[0].write_bytes(b"PK")  # a pass-2 file is not a run
    (cache / (p1[2].name + ".tmp.npz")).write_bytes(b"PK")  # a write cut by the signal
    assert interrupted_message("v2x-sweep", cache, [job, job]) == (
        f"v2x-sweep: interrupted; 2 of 6 runs are cached in {cache} and resume next time")
