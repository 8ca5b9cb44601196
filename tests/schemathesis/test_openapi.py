"""Property-based run of the OpenAPI contract against the real server on the tiny bundle.

schemathesis generates valid and invalid requests for every operation of proto/openapi.yaml (its
coverage, fuzzing and stateful phases). No answer may be a 5xx, answers must match the document
(status codes, media types, schemas, headers), and every 4xx must be the `Error` body
`{code, message}` (hooks.py). A second run does the same on a server with API keys; a third
points the job ids at a finished job, so file names, event ids and cancels reach real data.

Bounded: `MT_SCHEMATHESIS_EXAMPLES` cases per operation and phase (default 50). The seed is printed;
`MT_SCHEMATHESIS_SEED` repeats a run.
"""
from __future__ import annotations

import hashlib
import json
import os
import random
import subprocess
import sys
import time
from pathlib import Path

import pytest
import requests

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
SPEC = REPO / "proto" / "openapi.yaml"
TINY_BUNDLE = REPO / "models" / "bundles" / "tiny"
FIXTURES = REPO / "tests" / "fixtures" / "material"
SCHEMATHESIS = Path(sys.executable).with_name("schemathesis")
EXAMPLES = int(os.environ.get("MT_SCHEMATHESIS_EXAMPLES", "50"))
# Positive-data acceptance assumes any schema-valid request succeeds; an upload is schema-valid
# as any bytes, and opaque cursors, grayscale normal maps and the like are rightly refused.
EXCLUDED_CHECKS = "positive_data_acceptance"


def service_binary() -> Path:
    for profile in ("debug", "release"):
        p = REPO / "target" / profile / "material-transfer"
        if p.exists():
            return p
    raise AssertionError("the service binary is not built: `make test` runs `cargo test` first")


class Server:
    """`material-transfer serve` on a free port, stopped with SIGTERM."""

    def __init__(self, data_dir: Path, log: Path, extra: tuple[str, ...] = (), headers: dict | None = None):
        self.log = log
        self.headers = headers or {}
        env = {**os.environ, "MT_INTRA_SPINNING": "false", "RUST_LOG": "info"}
        self.proc = subprocess.Popen(
            [str(service_binary()), "serve", "--bundle", str(TINY_BUNDLE), "--data-dir", str(data_dir),
             "--bind", "127.0.0.1:0", "--workers", "1", "--intra-threads", "1", *extra],
            stdout=subprocess.PIPE, stderr=log.open("w"), stdin=subprocess.DEVNULL, text=True, env=env)
        line = self.proc.stdout.readline()
        assert line.startswith("listening on "), f"the server did not start: {line!r}\n{log.read_text()}"
        self.base = line.split()[-1]
        deadline = time.monotonic() + 120
        while requests.get(f"{self.base}/ready", headers=self.headers, timeout=10).status_code != 200:
            assert time.monotonic() < deadline, f"not ready in time:\n{log.read_text()}"
            time.sleep(0.2)

    def stop(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


def serve(tmp_path_factory, extra: tuple[str, ...] = (), headers: dict | None = None):
    if not (TINY_BUNDLE / "manifest.json").exists():
        pytest.skip("tiny bundle not exported")
    root = tmp_path_factory.mktemp("api")
    s = Server(root / "data", root / "server.log", extra, headers)
    yield s
    s.stop()
    log = s.log.read_text()
    assert "panicked" not in log, f"the server panicked:\n{log}"


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    yield from serve(tmp_path_factory)


KEY = "attack-test-key"


@pytest.fixture(scope="module")
def keyed_server(tmp_path_factory):
    keys = tmp_path_factory.mktemp("keys") / "api-keys"
    keys.write_text(f"tester {hashlib.sha256(KEY.encode()).hexdigest()}\n")
    yield from serve(tmp_path_factory, ("--api-keys", str(keys)), {"Authorization": f"Bearer {KEY}"})


def finished_job(base: str) -> str:
    """A small job run to the end, with previews and every map format."""
    spec = {"projection": {"iterations": 2}, "transfer": {"iterations": 3}, "refine": {"iterations": 2},
            "preview_every": 1, "outputs": {"formats": ["png8", "png16", "exr"]}, "seed": 1}
    with (FIXTURES / "brick_128.png").open("rb") as albedo, (FIXTURES / "gravel_128.png").open("rb") as target:
        r = requests.post(f"{base}/jobs", files={"spec": (None, json.dumps(spec), "application/json"),
                                                 "albedo": albedo, "target": target}, timeout=60)
    assert r.status_code == 202, r.text
    job = r.json()["id"]
    deadline = time.monotonic() + 300
    while (state := requests.get(f"{base}/jobs/{job}", timeout=10).json()["state"]) in ("queued", "running"):
        assert time.monotonic() < deadline, "the job did not finish in time"
        time.sleep(0.2)
    assert state == "succeeded"
    return job


def run_schemathesis(base: str, work: Path, name: str, extra: list[str], config: str = "") -> dict:
    seed = int(os.environ.get("MT_SCHEMATHESIS_SEED") or random.randrange(2**31))
    print(f"{name}: schemathesis seed {seed} (MT_SCHEMATHESIS_SEED={seed} repeats it)")
    report = work / f"{name}.json"
    check_log = work / f"{name}.errors"
    check_log.write_text("")
    config_file = work / f"{name}.toml"
    config_file.write_text(config)
    cmd = [str(SCHEMATHESIS), "--config-file", str(config_file), "run", str(SPEC), "--url", base,
           "--checks", "all", "--exclude-checks", EXCLUDED_CHECKS, "--max-examples", str(EXAMPLES),
           "--seed", str(seed), "--workers", "1", "--request-timeout", "30", "--generation-database", "none",
           "--report", "json", "--report-json-path", str(report), "--no-color", *extra]
    env = {**os.environ, "SCHEMATHESIS_HOOKS": str(HERE / "hooks.py"), "MT_ERROR_CHECK_LOG": str(check_log)}
    out = subprocess.run(cmd, cwd=work, env=env, capture_output=True, text=True, timeout=900)
    r = json.loads(report.read_text())
    checked = len(check_log.read_text().split())
    cases = r["test_cases"]
    print(f"{name}: {r['operations']['tested']} operations, {cases['generated']} cases, "
          f"{cases['unique_failures']} failures, {len(r['errors'])} errors, {checked} 4xx bodies checked, "
          f"{r['running_time']:.0f} s")
    assert out.returncode == 0 and not r["failures"] and not r["errors"], out.stdout[-20000:] + out.stderr[-5000:]
    assert checked > 0, "the {code, message} check never ran"
    return r


def test_no_server_errors_and_every_error_is_code_and_message(server, tmp_path):
    r = run_schemathesis(server.base, tmp_path, "all-operations", [])
    assert r["operations"]["tested"] == r["operations"]["total"]


def test_the_same_with_api_keys(keyed_server, tmp_path):
    # With a key every operation behaves as without keys; `ignored_auth` sends requests without it
    # and expects a 401 `Error`.
    r = run_schemathesis(keyed_server.base, tmp_path, "api-keys", ["--header", f"Authorization: Bearer {KEY}"])
    assert r["operations"]["tested"] == r["operations"]["total"]


def test_the_same_against_a_finished_job(server, tmp_path):
    job = finished_job(server.base)
    # Every generated job id is the finished job's; DELETE would take it away from the others.
    config = f'[parameters]\n"path.id" = "{job}"\n'
    r = run_schemathesis(server.base, tmp_path, "finished-job", ["--include-path-regex", "^/jobs/",
                                                                 "--exclude-method", "DELETE"], config)
    assert r["operations"]["tested"] >= 6
    assert not r["warnings"]["missing_test_data"], "the job id did not reach the operations"
    assert requests.get(f"{server.base}/jobs/{job}/result", timeout=10).status_code == 200


class FakeResponse:
    def __init__(self, status: int, media: str, body: bytes):
        self.status_code, self.headers, self.content = status, {"content-type": [media]}, body


@pytest.mark.parametrize("status,media,body", [
    (404, "text/plain", b"Not Found"),
    (400, "application/json", b'{"error": "bad"}'),
    (422, "application/json", b'{"code": "no_such_code", "message": "x"}'),
    (413, "application/json", b'{"code": "payload_too_large", "message": ""}'),
    (415, "application/json", b'{"code": "unknown_format", "message": "x", "detail": 1}'),
])
def test_the_error_check_refuses_what_a_broken_service_would_send(status, media, body):
    sys.path.insert(0, str(HERE))
    from hooks import error_body_is_code_and_message

    with pytest.raises(AssertionError):
        error_body_is_code_and_message(None, FakeResponse(status, media, body), None)
    ok = FakeResponse(404, "application/json", b'{"code": "job_not_found", "message": "no job", "field": "id"}')
    assert error_body_is_code_and_message(None, ok, None) is None
