"""What can be checked without a container engine: the Dockerfile's paths, base images, entry
point and install line, that the compose, Prometheus, Grafana and Kubernetes files parse and point
at the service's real routes and metrics, and that docker/test-image.sh (which builds and runs the
images with podman, where it can) skips with one line where it cannot."""

import importlib.util
import io
import json
import os
import re
import shutil
import subprocess
from pathlib import Path

import tomllib
import yaml

from vadv2.service.metrics import Metrics

ROOT = Path(__file__).resolve().parents[2]
DOCKER = ROOT / "docker"


def stages(text: str) -> dict[str, str]:
    parts = re.split(r"^FROM .* AS (\w+)$", text, flags=re.M)
    return dict(zip(parts[1::2], parts[2::2], strict=True))


def test_base_images_are_build_arguments_defaulting_to_the_public_ones():
    text = (DOCKER / "Dockerfile").read_text()
    head = text[: text.index("\nFROM ")]  # an ARG used in FROM must come before the first FROM
    args = dict(re.findall(r"^ARG (\w+)=(\S+)$", head, flags=re.M))
    assert args["BASE_IMAGE"] == "python:3.11-slim"
    assert args["RAY_IMAGE"].startswith("rayproject/ray:")
    froms = dict((stage, image) for image, stage in re.findall(r"^FROM (\S+) AS (\w+)$", text, flags=re.M))
    assert froms == {"runtime": "${BASE_IMAGE}", "trainer": "${BASE_IMAGE}", "ray": "${RAY_IMAGE}"}


def test_dockerignore_keeps_the_venv_out_but_not_what_the_images_copy():
    ignored = {
        line.strip()
        for line in (DOCKER / "Dockerfile.dockerignore").read_text().splitlines()
        if line.strip() and not line.startswith("#")
    }
    assert {".venv", "data", "runs"} <= ignored
    copied = set()
    for src in re.findall(r"^COPY (\S+(?: \S+)*) \S+$", (DOCKER / "Dockerfile").read_text(), flags=re.M):
        copied |= {p for p in src.split() if not p.startswith("--")}
    assert copied == {"pyproject.toml", "README.md", "models", "exporter", "service"}
    assert not copied & ignored


def test_image_script_skips_with_one_line_where_podman_is_missing(tmp_path):
    script = DOCKER / "test-image.sh"
    assert os.access(script, os.X_OK)
    subprocess.run(["bash", "-n", str(script)], check=True)
    bin_dir = tmp_path / "bin"  # a PATH with the shell's basics but no podman
    bin_dir.mkdir()
    for tool in ("dirname", "python3"):
        if found := shutil.which(tool):
            (bin_dir / tool).symlink_to(found)
    out = subprocess.run(
        [shutil.which("bash"), str(script)],
        capture_output=True,
        text=True,
        timeout=30,
        env={"PATH": str(bin_dir), "VADV2_TEST_WORK": str(tmp_path / "work")},
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.splitlines() == [
        "test-image: skipped: podman is not installed (apt-get install podman runc mmdebstrap prometheus)"
    ]
    assert out.stderr == ""


def test_image_probe_writes_pngs_the_service_decodes_and_reads_every_dashboard_query():
    spec = importlib.util.spec_from_file_location("probe", DOCKER / "test_image_probe.py")
    probe = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(probe)
    from PIL import Image

    pixels = bytes(range(256)) * 3
    image = Image.open(io.BytesIO(probe.png(pixels, 64, 12)))
    assert image.mode == "L" and image.size == (64, 12) and image.tobytes() == pixels
    text = (DOCKER / "test-image.sh").read_text()
    assert "docker/grafana/dashboards/vadv2.json" in text and "promtool check config" in text
    for target in ("runtime", "ray", "trainer"):
        assert f"build {target} " in text


def test_dockerfile_copies_existing_paths_and_runs_the_console_script():
    text = (DOCKER / "Dockerfile").read_text()
    for src in re.findall(r"^COPY (\S+(?: \S+)*) \S+$", text, flags=re.M):
        for path in src.split():
            if not path.startswith("--"):  # --chown and friends are flags, not sources
                assert (ROOT / path).exists(), path
    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    runtime = stages(text)["runtime"]
    entry = json.loads(re.search(r"^ENTRYPOINT (.+)$", runtime, flags=re.M).group(1))
    assert entry == ["vadv2-serve"] and "vadv2-serve" in scripts
    assert (
        re.search(r"^USER vadv2$", runtime, flags=re.M) and "HEALTHCHECK" in runtime and "/readyz" in runtime
    )
    assert "EXPOSE 8000" in runtime


def test_runtime_image_installs_the_runtime_dependencies_without_torch():
    runtime = stages((DOCKER / "Dockerfile").read_text())["runtime"]
    install = re.search(r"^RUN pip install (\S+)", runtime, flags=re.M).group(1)
    assert install == "."  # the root distribution without extras: exactly [project].dependencies
    deps = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    assert not any(d.startswith("torch") for d in deps)
    assert not any("torch" in line for line in runtime.splitlines() if not line.lstrip().startswith("#"))
    trainer = stages((DOCKER / "Dockerfile").read_text())["trainer"]
    assert ".[train,export]" in trainer


def test_compose_prometheus_and_grafana_point_at_the_service():
    compose = yaml.safe_load((DOCKER / "compose.yaml").read_text())
    assert {"vadv2", "prometheus", "grafana"} <= set(compose["services"])
    assert compose["services"]["vadv2"]["build"]["dockerfile"] == "docker/Dockerfile"
    prom = yaml.safe_load((DOCKER / "prometheus.yml").read_text())
    job = prom["scrape_configs"][0]
    assert job["metrics_path"] == "/metrics" and job["static_configs"][0]["targets"] == ["vadv2:8000"]
    for f in (DOCKER / "grafana" / "provisioning").rglob("*.yml"):
        assert yaml.safe_load(f.read_text())["apiVersion"] == 1


def test_dashboard_queries_use_metrics_the_service_exports():
    dashboard = json.loads((DOCKER / "grafana" / "dashboards" / "vadv2.json").read_text())
    metrics = Metrics()
    exported = {m.name for m in metrics.registry.collect()}
    variables = {v["name"]: v for v in dashboard["templating"]["list"]}
    variable = variables["version"]
    assert variable["query"] == "label_values(vadv2_model_loaded, version)"
    assert variable["multi"] and variable["includeAll"] and variable["allValue"] == ".*"
    # Every metric that carries the answering version is filtered by the dashboard's version picker.
    versioned = {m._name for m in vars(metrics).values() if "model_version" in getattr(m, "_labelnames", ())}
    exprs = [t["expr"] for p in dashboard["panels"] for t in p.get("targets", [])]  # rows have none
    used = {name for v in variables.values() for name in re.findall(r"vadv2_[a-z0-9_]+", v["query"])}
    for expr in exprs:
        named = set(re.findall(r"vadv2_[a-z0-9_]+", expr))
        used |= named
        for name in named:
            if re.sub(r"_(bucket|sum|count|total)$", "", name) in versioned:
                assert re.search(rf'{name}\{{[^}}]*model_version=~"\$version"', expr), expr
    base = {re.sub(r"_(bucket|sum|count|total)$", "", u) for u in used}
    assert base <= exported, base - exported
    assert "vadv2_shadow_top1_agree" in base and "vadv2_model_loaded" in base
    titles = " ".join(p["title"] for p in dashboard["panels"]).lower()
    for needed in ("request rate", "p99", "queue wait", "batch size", "rejections", "fallback", "shadow"):
        assert needed in titles


def test_kubernetes_manifest_probes_our_endpoints():
    docs = list(yaml.safe_load_all((DOCKER / "k8s" / "deployment.yaml").read_text()))
    assert [d["kind"] for d in docs] == ["Deployment", "Service", "HorizontalPodAutoscaler"]
    container = docs[0]["spec"]["template"]["spec"]["containers"][0]
    assert container["readinessProbe"]["httpGet"]["path"] == "/readyz"
    assert container["livenessProbe"]["httpGet"]["path"] == "/healthz"


def test_rayservice_runs_our_serve_application_from_the_ray_image():
    doc = yaml.safe_load((DOCKER / "k8s" / "rayservice.yaml").read_text())
    assert doc["kind"] == "RayService"
    app = yaml.safe_load(doc["spec"]["serveConfigV2"])["applications"][0]
    module, attr = app["import_path"].split(":")
    import importlib

    from vadv2.service.ray_serve import deployment_options

    builder = getattr(importlib.import_module(module), attr)
    assert callable(builder)
    options, env = deployment_options(app["args"])  # the manifest's arguments are accepted as they are
    assert options["autoscaling_config"]["max_replicas"] == app["args"]["max_replicas"]
    text = (DOCKER / "Dockerfile").read_text()
    ray_stage = stages(text)["ray"]
    version = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["optional-dependencies"]["ray"][
        0
    ]
    assert doc["spec"]["rayClusterConfig"]["rayVersion"] in version  # one Ray version everywhere
    assert f"rayproject/ray:{doc['spec']['rayClusterConfig']['rayVersion']}" in text
    assert '".[ray]"' in ray_stage
    images = {
        c["image"]
        for group in [
            doc["spec"]["rayClusterConfig"]["headGroupSpec"],
            *doc["spec"]["rayClusterConfig"]["workerGroupSpecs"],
        ]
        for c in group["template"]["spec"]["containers"]
    }
    assert images == {"vadv2-serve-ray:latest"}
