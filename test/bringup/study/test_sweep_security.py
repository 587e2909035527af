"""A remote cluster over TLS: v2x-study --scheduler tls://... --tls-config FILE runs on it;
the TLS and scheduler options fail with one line and exit 2."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import pytest
from v2x_bringup.study.study import main as study_main

OPENSSL = shutil.which("openssl")


def _certificate(tmp: Path) -> tuple[Path, Path]:
    """A self-signed certificate for 127.0.0.1 (its own CA) and its key."""
    assert OPENSSL is not None
    cert, key = tmp / "cert.pem", tmp / "key.pem"
    subprocess.run(
        [OPENSSL, "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", str(key), "-out", str(cert),
         "-days", "1", "-subj", "/CN=127.0.0.1", "-addext", "subjectAltName=IP:127.0.0.1"],
        check=True, capture_output=True, timeout=60,
    )  # fmt: skip
    return cert, key


@pytest.mark.skipif(OPENSSL is None, reason="needs the openssl command to make a test certificate")
def test_study_runs_on_a_tls_cluster_with_settings_from_a_file(tmp_path: Path) -> None:
    from distributed import LocalCluster, Security

    cert, key = _certificate(tmp_path)
    sec = Security(
        tls_ca_file=str(cert),
        tls_scheduler_cert=str(cert), tls_scheduler_key=str(key),
        tls_worker_cert=str(cert), tls_worker_key=str(key),
        tls_client_cert=str(cert), tls_client_key=str(key),
        require_encryption=True,
    )  # fmt: skip
    tls_file = tmp_path / "tls.yaml"
    # relative names: read from the file's directory
    tls_file.write_text(
        "distributed:\n  comm:\n    tls:\n      ca-file: cert.pem\n      client:\n        cert: cert.pem\n"
        "        key: key.pem\n"
    )
    with LocalCluster(
        n_workers=1, threads_per_worker=1, processes=False, protocol="tls://", host="127.0.0.1",
        security=sec, dashboard_address=None,
    ) as cluster:  # fmt: skip
        address = cluster.scheduler_address
        assert address.startswith("tls://127.0.0.1:")
        out = tmp_path / "out"
        args = ["--runs", "1", "--max-exchanges", "4", "--out", str(out), "--scheduler", address]
        assert study_main([*args, "--tls-config", str(tls_file)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["engine"] == address and summary["runs"] == 1


@pytest.mark.parametrize(
    ("extra", "needle"),
    [
        (["--scheduler", "tls://127.0.0.1:1"], "needs --tls-config FILE"),
        (["--scheduler", "127.0.0.1:8786"], "must be tcp://HOST:PORT or tls://HOST:PORT"),
        (["--tls-config", "x.yaml"], "applies to a tls:// --scheduler only"),
        (["--workers", "-1"], "--workers=-1 must be >= 0"),
        (["--scheduler", "tls://127.0.0.1:1", "--tls-config", "{missing}"], "cannot be read"),
        (["--scheduler", "tls://127.0.0.1:1", "--tls-config", "{no_ca}"], "distributed.comm.tls.ca-file is missing"),
        (["--scheduler", "tls://127.0.0.1:1", "--tls-config", "{bad_cert}"], "client.cert='nope.pem' does not exist"),
    ],
)
def test_engine_options_fail_with_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], extra: list[str], needle: str
) -> None:
    (tmp_path / "no_ca.yaml").write_text("distributed:\n  comm:\n    tls:\n      client: {cert: a.pem}\n")
    (tmp_path / "ca.pem").write_text("")
    (tmp_path / "bad_cert.yaml").write_text(
        "distributed:\n  comm:\n    tls:\n      ca-file: ca.pem\n      client: {cert: nope.pem}\n"
    )
    names = {n: tmp_path / f"{n}.yaml" for n in ("missing", "no_ca", "bad_cert")}
    extra = [a.format(**names) for a in extra]
    assert study_main(["--runs", "1", "--max-exchanges", "2", "--out", str(tmp_path / "o"), *extra]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0], err


def test_a_worker_with_other_code_is_refused() -> None:
    """The code version is part of every cache key: a worker that runs other code would fill
    the cache with numbers of another program, so the engine refuses it, naming the worker."""
    from v2x_bringup.errors import StudyError
    from v2x_bringup.study.cluster import _check_versions
    from v2x_bringup.study.core.codeversion import code_versions

    class FakeClient:
        def __init__(self, versions: dict[str, object]) -> None:
            self.versions = versions

        def run(self, fn: object) -> dict[str, object]:
            assert fn is code_versions
            return self.versions

    mine = code_versions()
    _check_versions(FakeClient({"tcp://a:1": list(mine), "tcp://b:2": mine}))  # lists travel too
    with pytest.raises(StudyError, match=r"worker tcp://b:2 runs code version .* \(1 of 2 differ\)"):
        _check_versions(FakeClient({"tcp://a:1": mine, "tcp://b:2": (mine[0], "0" * 16)}))
