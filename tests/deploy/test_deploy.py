"""Offline checks of deploy/: the Dockerfile lints and copies files that exist and that the build
context keeps, its ONNX Runtime library is the one the pinned wheel ships, the probe paths are
routes the real server answers, the Kubernetes manifests build with kustomize and validate
against the Kubernetes schemas, the compose file wires the service to PostgreSQL, and the
secrets (database password, store URL, webhook secret, API keys) reach the server as files,
with none on a command line and no default password.

No Docker daemon and no cluster are needed (nor used): the image itself is not built here.
"""
from __future__ import annotations

import fnmatch
import json
import os
import re
import shutil
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

import pytest
import yaml

REPO = Path(__file__).resolve().parents[2]
DEPLOY = REPO / "deploy"
DOCKERFILE = DEPLOY / "Dockerfile"
BIN = Path(sys.executable).parent
TINY_BUNDLE = REPO / "models" / "bundles" / "tiny"


def tool(name: str) -> str:
    """A tool from the venv (tests/deploy/requirements.txt), else from the PATH."""
    p = BIN / name
    if p.exists():
        return str(p)
    found = shutil.which(name)
    assert found, f"{name} is not installed: `make test-deploy` installs tests/deploy/requirements.txt"
    return found


def instructions() -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) of the Dockerfile, continuation lines joined, comments dropped."""
    out, buf = [], ""
    for line in DOCKERFILE.read_text().splitlines():
        if not buf and (not line.strip() or line.lstrip().startswith("#")):
            continue
        buf += line.rstrip()
        if buf.endswith("\\"):
            buf = buf[:-1] + " "
            continue
        word, _, rest = buf.strip().partition(" ")
        out.append((word.upper(), rest.strip()))
        buf = ""
    return out


def arg_default(name: str) -> str:
    for ins, rest in instructions():
        if ins == "ARG" and rest.startswith(f"{name}="):
            return rest.split("=", 1)[1]
    raise AssertionError(f"no ARG {name}=... in the Dockerfile")


def final_env() -> dict[str, str]:
    """ENV of the last stage, ${ORT_VERSION} expanded."""
    stages = [i for i, (ins, _) in enumerate(instructions()) if ins == "FROM"]
    env = {}
    for ins, rest in instructions()[stages[-1]:]:
        if ins == "ENV":
            for k, v in re.findall(r"(\w+)=(\S+)", rest):
                env[k] = v.replace("${ORT_VERSION}", arg_default("ORT_VERSION"))
    return env


def test_dockerfile_lints():
    hadolint = tool("hadolint")
    r = subprocess.run([hadolint, "--config", str(DEPLOY / ".hadolint.yaml"), str(DOCKERFILE)],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
    # The linter does look: an unpinned base image and `cd` in RUN are findings.
    bad = subprocess.run([hadolint, "--config", str(DEPLOY / ".hadolint.yaml"), "-"],
                         input="FROM debian\nRUN cd /tmp && ls\n", capture_output=True, text=True)
    assert bad.returncode != 0 and "DL3006" in bad.stdout, bad.stdout


def dockerignore_keeps(path: str) -> bool:
    """Whether the build context keeps `path` under the root .dockerignore (last match wins)."""
    keep = True
    for line in (REPO / ".dockerignore").read_text().splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        negate = line.startswith("!")
        pattern = line.lstrip("!").rstrip("/")
        parts = path.split("/")
        # A pattern matches the path or one of its parent folders.
        if any(fnmatch.fnmatchcase("/".join(parts[:n]), pattern) for n in range(1, len(parts) + 1)):
            keep = negate
    return keep


def test_copy_sources_exist_are_committed_and_in_the_build_context():
    tracked = set(subprocess.run(["git", "ls-files"], cwd=REPO, capture_output=True, text=True,
                                 check=True).stdout.splitlines())
    copies = [rest.split() for ins, rest in instructions() if ins == "COPY"]
    local = [args for args in copies if not any(a.startswith("--from=") for a in args)]
    assert local, "the Dockerfile copies nothing from the context"
    for args in local:
        for src in [a for a in args if not a.startswith("--")][:-1]:
            src = src.rstrip("/")
            path = REPO / src
            assert path.exists(), f"COPY {src}: no such file in the repository"
            files = [str(p.relative_to(REPO)) for p in ([path] if path.is_file() else path.rglob("*"))
                     if p.is_file()]
            committed = [f for f in files if f in tracked]
            assert committed, f"COPY {src}: nothing of it is committed, a clean checkout lacks it"
            for f in committed:
                assert dockerignore_keeps(f), f"COPY {src}: .dockerignore leaves {f} out of the context"
    # What the build reads besides src/: the build script and what it and the code embed.
    copied = {s.rstrip("/").lstrip("./") for args in local for s in [a for a in args if not a.startswith("--")][:-1]}
    needed = {"Cargo.toml", "Cargo.lock", "src", "benches"}
    if (REPO / "build.rs").exists():
        needed.add("build.rs")
        needed |= {m.split("/")[0] for m in re.findall(r'"((?:proto|models|examples)/[^"]+)"',
                                                        (REPO / "build.rs").read_text())}
    for f in (REPO / "src").rglob("*.rs"):
        # Unit tests (the `#[cfg(test)]` module at the end of a file) are not built in the image.
        code = f.read_text().split("#[cfg(test)]")[0]
        for m in re.findall(r'include_(?:str|bytes)!\("([^"]+)"\)', code):
            needed.add(str((f.parent / m).resolve().relative_to(REPO)).split("/")[0])
    assert needed <= copied, f"the build stage lacks {needed - copied}"
    # The build context leaves out what the image must not carry.
    for f in ("target/debug/material-transfer", ".venv/bin/python", "models/bundles/tiny/manifest.json"):
        assert not dockerignore_keeps(f), f"{f} would be sent to the build"


def test_onnxruntime_is_the_pinned_wheel_and_the_binary_finds_it():
    pins = dict(line.split("==") for line in (REPO / "models" / "requirements.txt").read_text().split()
                if "==" in line)
    version = arg_default("ORT_VERSION")
    assert pins["onnxruntime"] == version, "deploy/Dockerfile and models/requirements.txt pin different onnxruntime"
    env = final_env()
    # src/runtime/ort_env.rs reads ORT_DYLIB_PATH first; the image has no venv and no python3.
    lib = env["ORT_DYLIB_PATH"]
    assert lib == f"/opt/onnxruntime/libonnxruntime.so.{version}"
    text = DOCKERFILE.read_text()
    assert "unpacked/onnxruntime/capi/libonnxruntime.so.${ORT_VERSION}" in text
    assert "COPY --from=ort /ort/ /opt/onnxruntime/" in text
    # The wheel of that version ships the library under that name (the venv holds the same wheel).
    import onnxruntime  # noqa: PLC0415 - only this test needs it
    assert onnxruntime.__version__ == version
    capi = Path(onnxruntime.__file__).parent / "capi"
    assert (capi / f"libonnxruntime.so.{version}").is_file(), sorted(p.name for p in capi.iterdir())
    # The default bundle is where MT_BUNDLE says, as the image copies it.
    assert env["MT_BUNDLE"] == "/app/models/bundles/default"
    assert "COPY models/bundles/default /app/models/bundles/default" in text
    assert env["MT_DATA_DIR"] == "/data"
    users = [rest for ins, rest in instructions() if ins == "USER"]
    assert users and not users[-1].startswith(("0", "root")), "the image runs as root"


def k8s_docs(overlay: str = "embedded") -> list[dict]:
    """`kubectl kustomize` of deploy/k8s/embedded (one pod, the embedded store) or of
    deploy/k8s/postgres (replicas on PostgreSQL)."""
    r = subprocess.run([tool("kubectl"), "kustomize", str(DEPLOY / "k8s" / overlay)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    return [d for d in yaml.safe_load_all(r.stdout) if d]


def deployment(overlay: str = "embedded") -> dict:
    return next(d for d in k8s_docs(overlay) if d["kind"] == "Deployment")


def validate(path: Path) -> subprocess.CompletedProcess:
    return subprocess.run([tool("kubernetes-validate"), "--strict", "--quiet", str(path)],
                          capture_output=True, text=True)


@pytest.mark.parametrize("overlay", ["embedded", "postgres"])
def test_kubernetes_manifests_build_and_validate(tmp_path, overlay):
    docs = k8s_docs(overlay)
    kinds = {"Deployment", "Service", "PodDisruptionBudget", "PersistentVolumeClaim"}
    assert {d["kind"] for d in docs} == kinds | ({"HorizontalPodAutoscaler"} if overlay == "postgres" else set())
    out = tmp_path / "built.yaml"
    out.write_text(yaml.safe_dump_all(docs))
    r = validate(out)
    assert r.returncode == 0, r.stdout + r.stderr
    # The validator refuses what the API server would: an unknown field of a container.
    bad = [dict(d) for d in docs]
    dep = next(d for d in bad if d["kind"] == "Deployment")
    dep["spec"]["template"]["spec"]["containers"][0]["readinesProbe"] = {"httpGet": {"path": "/ready"}}
    out.write_text(yaml.safe_dump_all(bad))
    assert validate(out).returncode != 0


def test_the_embedded_store_runs_one_pod_at_a_time():
    """The server locks its data folder: a rolling update (new pod before the old one stops) or a
    second replica on the volume would find it taken. One pod, Recreate, no autoscaler."""
    docs = k8s_docs()
    dep = deployment()
    assert dep["spec"]["replicas"] == 1
    assert dep["spec"]["strategy"] == {"type": "Recreate"}
    assert not any(d["kind"] == "HorizontalPodAutoscaler" for d in docs)
    env = {e["name"] for e in dep["spec"]["template"]["spec"]["containers"][0].get("env", [])}
    assert "MT_STORE" not in env
    (pvc,) = [d for d in docs if d["kind"] == "PersistentVolumeClaim"]
    assert pvc["spec"]["accessModes"] == ["ReadWriteOnce"]


def test_replicas_run_on_postgres_with_a_shared_volume():
    docs = k8s_docs("postgres")
    dep = deployment("postgres")
    assert dep["spec"]["strategy"]["type"] == "RollingUpdate"
    (c,) = dep["spec"]["template"]["spec"]["containers"]
    env = {e["name"]: e for e in c["env"]}
    assert "MT_STORE" not in env, "the store URL holds the database password: a file, not the environment"
    assert secret_file(dep, "MT_STORE_FILE") == ("material-transfer-store", "url")
    assert env["MT_REPLICA_ID"]["valueFrom"]["fieldRef"]["fieldPath"] == "metadata.name"
    (pvc,) = [d for d in docs if d["kind"] == "PersistentVolumeClaim"]
    assert pvc["spec"]["accessModes"] == ["ReadWriteMany"]
    # The base's probes and lock-down are kept.
    assert c["readinessProbe"]["httpGet"]["path"] == "/ready"
    assert c["securityContext"]["readOnlyRootFilesystem"] is True


def test_the_deployment_is_locked_down_and_probed():
    pod = deployment()["spec"]["template"]["spec"]
    (c,) = pod["containers"]
    assert pod["securityContext"]["runAsNonRoot"] is True
    assert c["securityContext"]["readOnlyRootFilesystem"] is True
    assert c["securityContext"]["allowPrivilegeEscalation"] is False
    assert c["readinessProbe"]["httpGet"]["path"] == "/ready"
    assert c["livenessProbe"]["httpGet"]["path"] == "/health"
    for kind in ("requests", "limits"):
        assert {"cpu", "memory"} <= set(c["resources"][kind]), kind
    # Every path it writes is a volume: the data folder and /tmp; the others are read-only secrets.
    writable = {m["mountPath"] for m in c["volumeMounts"] if not m.get("readOnly")}
    assert writable == {final_env()["MT_DATA_DIR"], "/tmp"}
    volumes = {v["name"]: v for v in pod["volumes"]}
    for m in c["volumeMounts"]:
        if m.get("readOnly"):
            assert "secret" in volumes[m["name"]], m
    # The grace period covers the server's own shutdown grace (--shutdown-grace-secs, 30 s).
    assert pod["terminationGracePeriodSeconds"] > 30
    svc = next(d for d in k8s_docs() if d["kind"] == "Service")
    pdb = next(d for d in k8s_docs() if d["kind"] == "PodDisruptionBudget")
    labels = deployment()["spec"]["template"]["metadata"]["labels"]
    for selector in (svc["spec"]["selector"], pdb["spec"]["selector"]["matchLabels"]):
        assert selector.items() <= labels.items(), selector


def test_the_autoscaler_scales_on_the_shared_queue_as_one_external_figure():
    """Every replica reports the depth of the whole shared queue. As a Pods metric the HPA would
    average N copies of it and grow to maxReplicas; as an External metric with a per-pod target it
    asks for ceil(depth / target) replicas. The adapter serves it, as the max over replicas."""
    hpa = next(d for d in k8s_docs("postgres") if d["kind"] == "HorizontalPodAutoscaler")
    (metric,) = hpa["spec"]["metrics"]
    assert metric["type"] == "External"
    assert metric["external"]["target"]["type"] == "AverageValue"
    name = metric["external"]["metric"]["name"]
    rules = yaml.safe_load((DEPLOY / "k8s" / "postgres" / "prometheus-adapter-rules.yaml").read_text())
    (rule,) = [r for r in rules["externalRules"] if r["name"]["as"] == name]
    assert name in rule["seriesQuery"] and rule["metricsQuery"].startswith("max(")
    assert hpa["spec"]["scaleTargetRef"]["name"] == deployment("postgres")["metadata"]["name"]


def probe_paths() -> dict[str, str]:
    """Every path deploy/ probes, by where it comes from."""
    health = re.search(r"http://127\.0\.0\.1:\$\{MT_BIND##\*:\}(/[^\"\s]*)", healthcheck_command())
    paths = {"HEALTHCHECK": health.group(1)}
    pod = deployment()["spec"]["template"]
    (c,) = pod["spec"]["containers"]
    for probe in ("readinessProbe", "livenessProbe", "startupProbe"):
        paths[probe] = c[probe]["httpGet"]["path"]
    paths["prometheus.io/path"] = pod["metadata"]["annotations"]["prometheus.io/path"]
    return paths


def healthcheck_command() -> str:
    """The HEALTHCHECK's shell command (`CMD ["sh", "-c", "..."]`)."""
    hc = next(rest for ins, rest in instructions() if ins == "HEALTHCHECK")
    argv = json.loads(hc.split(" CMD ", 1)[1])
    assert argv[:2] == ["sh", "-c"], argv
    return argv[2]


def test_ports_agree():
    port = final_env()["MT_BIND"].rsplit(":", 1)[1]
    expose = [rest for ins, rest in instructions() if ins == "EXPOSE"]
    assert expose == [port]
    assert final_env()["MT_BIND"] == f"0.0.0.0:{port}"
    (c,) = deployment()["spec"]["template"]["spec"]["containers"]
    assert [p["containerPort"] for p in c["ports"]] == [int(port)]
    compose = yaml.safe_load((DEPLOY / "compose.yaml").read_text())
    assert compose["services"]["material-transfer"]["ports"] == [f"127.0.0.1:{port}:{port}"]


def test_the_onnxruntime_wheel_is_checked_against_its_hash():
    """The image takes its ONNX Runtime from a downloaded wheel: its sha256 must match the pinned
    one before anything of it is used."""
    assert re.fullmatch(r"[0-9a-f]{64}", arg_default("ORT_WHEEL_SHA256"))
    (download,) = [rest for ins, rest in instructions() if ins == "RUN" and "pip download" in rest]
    check = download.index("sha256sum -c")
    assert "${ORT_WHEEL_SHA256}" in download[:check] and check < download.index("zipfile -e")


def test_images_are_tagged_with_the_version_and_restart():
    """Not `:latest` (a rollout would not know what changed); compose restarts what dies."""
    version = re.search(r'^version = "([^"]+)"', (REPO / "Cargo.toml").read_text(), re.M).group(1)
    compose = yaml.safe_load((DEPLOY / "compose.yaml").read_text())
    assert compose["services"]["material-transfer"]["image"] == f"material-transfer:{version}"
    kust = yaml.safe_load((DEPLOY / "k8s" / "embedded" / "kustomization.yaml").read_text())
    assert [i["newTag"] for i in kust["images"]] == [version]
    for name, svc in compose["services"].items():
        assert svc.get("restart") == "unless-stopped", name


def service_binary() -> Path:
    for profile in ("debug", "release"):
        p = REPO / "target" / profile / "material-transfer"
        if p.exists():
            return p
    raise AssertionError("the service binary is not built: `make test` runs `cargo test` first")


def get(url: str) -> int:
    try:
        with urllib.request.urlopen(url, timeout=10) as r:
            return r.status
    except urllib.error.HTTPError as e:
        return e.code


def test_probe_paths_are_routes_the_server_answers(tmp_path):
    contract = yaml.safe_load((REPO / "proto" / "openapi.yaml").read_text())
    paths = probe_paths()
    for where, path in paths.items():
        assert "get" in contract["paths"].get(path, {}), f"{where} probes {path}, not a GET route of the contract"
    if not (TINY_BUNDLE / "manifest.json").exists():
        pytest.skip("tiny bundle not exported")
    log = tmp_path / "server.log"
    env = {**os.environ, "MT_INTRA_SPINNING": "false"}
    proc = subprocess.Popen([str(service_binary()), "serve", "--bundle", str(TINY_BUNDLE), "--data-dir",
                             str(tmp_path / "data"), "--bind", "127.0.0.1:0", "--intra-threads", "1"],
                            stdout=subprocess.PIPE, stderr=log.open("w"), stdin=subprocess.DEVNULL, text=True,
                            env=env)
    try:
        line = proc.stdout.readline()
        assert line.startswith("listening on "), f"{line!r}\n{log.read_text()}"
        base = line.split()[-1]
        deadline = time.monotonic() + 120
        for where, path in paths.items():
            # /ready answers 503 while the workers load the bundle, then 200.
            while (status := get(base + path)) != 200:
                assert status == 503 and time.monotonic() < deadline, f"{where}: GET {path} -> {status}"
                time.sleep(0.2)
        # The HEALTHCHECK itself, as the container's shell runs it, finds the port in MT_BIND.
        bind = base.removeprefix("http://")
        ok = subprocess.run(["sh", "-c", healthcheck_command()], env={**os.environ, "MT_BIND": bind})
        assert ok.returncode == 0, healthcheck_command()
        elsewhere = subprocess.run(["sh", "-c", healthcheck_command()], env={**os.environ, "MT_BIND": "0.0.0.0:9"},
                                   capture_output=True)
        assert elsewhere.returncode != 0
    finally:
        proc.terminate()
        proc.wait(timeout=30)


def test_compose_runs_the_service_on_postgres():
    compose = yaml.safe_load((DEPLOY / "compose.yaml").read_text())
    svc = compose["services"]["material-transfer"]
    build = svc["build"]
    assert (DEPLOY / build["context"] / build["dockerfile"]).resolve() == DOCKERFILE
    assert svc["command"] == ["serve"]
    env = compose_env(svc)
    assert "MT_STORE" not in env
    (store,) = [s for s in svc["secrets"] if env["MT_STORE_FILE"] == f"/run/secrets/{s}"]
    assert compose["secrets"][store]["file"].startswith("./secrets/")
    assert svc["depends_on"]["postgres"]["condition"] == "service_healthy"
    assert "healthcheck" in compose["services"]["postgres"]
    assert any(v.endswith(":" + final_env()["MT_DATA_DIR"]) for v in svc["volumes"])
    assert svc["read_only"] is True


def compose_env(service: dict) -> dict[str, str]:
    """A compose service's environment, from either of its forms (a map or `KEY=value` lines)."""
    env = service.get("environment", {})
    if isinstance(env, list):
        env = dict(e.split("=", 1) for e in env)
    return {k: str(v) for k, v in env.items()}


def secret_file(dep: dict, name: str) -> tuple[str, str]:
    """(Secret, key) of the file that the Deployment's environment variable `name` points to: the
    variable is a path in a read-only mount of a Secret volume, the file one of its keys."""
    pod = dep["spec"]["template"]["spec"]
    (c,) = pod["containers"]
    env = {e["name"]: e for e in c.get("env", [])}
    assert name in env and "value" in env[name], f"{name} is not set to a path"
    path = env[name]["value"]
    (mount,) = [m for m in c["volumeMounts"] if path.startswith(m["mountPath"].rstrip("/") + "/")]
    assert mount.get("readOnly") is True, mount
    volume = next(v for v in pod["volumes"] if v["name"] == mount["name"])
    secret = volume["secret"]
    assert not secret.get("optional", False), f"{name}: the Secret {secret['secretName']} must exist"
    file = path[len(mount["mountPath"].rstrip("/")) + 1:]
    items = {i["path"]: i["key"] for i in secret.get("items", [])}
    return secret["secretName"], items.get(file, file) if items else file


def server_env_vars() -> set[str]:
    """The MT_... variables the server reads (`serve --help`)."""
    r = subprocess.run([str(service_binary()), "serve", "--help"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    return set(re.findall(r"\[env: (MT_\w+)", r.stdout))


PASSWORD_DEFAULT = re.compile(r"\$\{\w*(PASSWORD|SECRET|KEY|STORE)\w*:?-", re.I)
URL_WITH_PASSWORD = re.compile(r"postgres(?:ql)?://[^/\s:@]+:[^/\s@]+@")


def test_no_password_is_on_a_command_line_or_defaulted():
    """The database password reaches no command line (`ps`, `docker inspect`, the pod spec) and has
    no default: compose starts only with the secret files of deploy/README.md."""
    text = (DEPLOY / "compose.yaml").read_text()
    assert not PASSWORD_DEFAULT.search(text), PASSWORD_DEFAULT.search(text).group(0)
    assert not URL_WITH_PASSWORD.search(text), "a postgres:// URL with a password in compose.yaml"
    compose = yaml.safe_load(text)
    for name, svc in compose["services"].items():
        env = compose_env(svc)
        assert "POSTGRES_PASSWORD" not in env, f"{name}: POSTGRES_PASSWORD_FILE instead"
        for k, v in env.items():
            assert not URL_WITH_PASSWORD.search(v), f"{name}: {k}"
    for overlay in ("embedded", "postgres"):
        (c,) = deployment(overlay)["spec"]["template"]["spec"]["containers"]
        for arg in c.get("command", []) + c.get("args", []):
            assert "postgres" not in arg and "secret" not in arg.lower(), f"{overlay}: {arg}"
        for e in c.get("env", []):
            assert not URL_WITH_PASSWORD.search(e.get("value", "")), f"{overlay}: {e['name']}"
            assert e["name"] not in ("MT_STORE", "MT_WEBHOOK_SECRET"), f"{overlay}: {e['name']} is a file's path instead"


def test_compose_gives_the_secrets_as_files():
    compose = yaml.safe_load((DEPLOY / "compose.yaml").read_text())
    secrets = compose["secrets"]
    # Each secret is a file the operator creates, outside git and outside the image's build context.
    for name, s in secrets.items():
        assert set(s) == {"file"} and s["file"].startswith("./secrets/"), (name, s)
        rel = "deploy/" + s["file"].removeprefix("./")
        assert not dockerignore_keeps(rel), f"{rel} would be sent to the build"
        ignored = subprocess.run(["git", "check-ignore", "-q", rel], cwd=REPO)
        assert ignored.returncode == 0, f"{rel} is not ignored by git"

    def wired(service: str, var: str) -> str:
        svc = compose["services"][service]
        path = compose_env(svc)[var]
        (secret,) = [s for s in svc.get("secrets", []) if path == f"/run/secrets/{s}"]
        assert secret in secrets
        return secret

    wired("postgres", "POSTGRES_PASSWORD_FILE")
    for var in ("MT_STORE_FILE", "MT_WEBHOOK_SECRET_FILE", "MT_API_KEYS"):
        wired("material-transfer", var)
    # The server reads every MT_... variable compose sets.
    unknown = set(compose_env(compose["services"]["material-transfer"])) - server_env_vars()
    assert not unknown, f"the server does not read {unknown}"


@pytest.mark.parametrize("overlay", ["embedded", "postgres"])
def test_kubernetes_mounts_the_webhook_secret_and_api_keys_from_a_secret(overlay):
    dep = deployment(overlay)
    assert secret_file(dep, "MT_WEBHOOK_SECRET_FILE") == ("material-transfer-secrets", "webhook-secret")
    assert secret_file(dep, "MT_API_KEYS") == ("material-transfer-secrets", "api-keys")
    (c,) = dep["spec"]["template"]["spec"]["containers"]
    unknown = {e["name"] for e in c["env"]} - server_env_vars()
    assert not unknown, f"the server does not read {unknown}"
