"""Model versions: a repository served by version policy, routing by version, model control through
tritonclient.http, a failed load that leaves the old version serving, a swap under concurrent
requests with every answer 200, and shadow agreement. Real exports of two tiny checkpoints."""

import shutil
import threading

import httpx
import numpy as np
import pytest
import tritonclient.http as triton_http
from starlette.requests import Request
from tritonclient.utils import InferenceServerException
from vadv2_client import GrpcPlannerClient, PlannerClient

from tests.conftest import LiveServer
from tests.service.test_service import scene_request
from vadv2.service.control import authorize
from vadv2.service.errors import ServiceError
from vadv2.service.settings import Settings
from vadv2.service.versions import select, version_dirs

TOKEN = "s3cret"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


def export(checkpoint, out, version):
    from vadv2.exporter.export import main as export_main

    argv = [
        str(checkpoint),
        "--out",
        str(out),
        "--version",
        str(version),
        "--no-int8",
        "--parity-samples",
        "8",
    ]
    assert export_main(argv) == 0
    return out / "vadv2" / str(version)


@pytest.fixture(scope="module")
def exports(tiny_checkpoint, tiny_checkpoint_b, tmp_path_factory):
    """vadv2/1 and vadv2/2 from the same checkpoint, vadv2/3 from the second one."""
    root = tmp_path_factory.mktemp("versions")
    return {
        "1": export(tiny_checkpoint, root, 1),
        "2": export(tiny_checkpoint, root, 2),
        "3": export(tiny_checkpoint_b, root, 3),
    }


def repository(tmp_path, exports, versions):
    for v in versions:
        shutil.copytree(exports[v], tmp_path / "vadv2" / v)
    return tmp_path


def plan(server, info, seed=0, **extra):
    return httpx.post(server.url + "/plan", json=scene_request(info, seed=seed, **extra), timeout=30)


def test_version_policy_and_folders(tmp_path):
    assert select("latest:1", ["1", "2", "10"]) == ["10"]
    assert select("latest:2", ["7"]) == ["7"]
    assert select("all", ["1", "2"]) == ["1", "2"]
    assert select("specific:2,10,11", ["1", "2", "10"]) == ["2", "10"]
    for name in ("9", "10", "2", "notes", "x1"):
        (tmp_path / "vadv2" / name).mkdir(parents=True)
    assert list(version_dirs(tmp_path, "vadv2")) == ["2", "9", "10"]  # numeric order, folders named by digits


def test_settings_refuse_what_cannot_work(tmp_path, tiny_model_dir):
    with pytest.raises(ValueError, match="need model_repository"):
        Settings(model_dir=tiny_model_dir, model_control_mode="explicit")
    with pytest.raises(ValueError, match="not both"):
        Settings(model_dir=tiny_model_dir, model_repository=tmp_path)
    with pytest.raises(ValueError, match="version_policy"):
        Settings(model_repository=tmp_path, version_policy="newest")


def test_repository_routes_by_version_with_a_shadow(tmp_path, exports):
    root = repository(tmp_path, exports, ["1", "2", "3"])
    server = LiveServer(None, model_repository=root, version_policy="all", shadow_version="3")
    try:
        info = httpx.get(server.url + "/model").json()
        roles = {v["version"]: (v["role"], v["default"]) for v in info["versions"]}
        # The shadow is loaded beside the others but answers only requests that name it.
        assert roles == {"1": ("serving", False), "2": ("serving", True), "3": ("shadow", False)}
        assert info["version"] == "2"
        answers = {
            v: plan(server, info, seed=5, model_version=v, return_distribution=True).json()
            for v in ("1", "2", "3")
        }
        default = plan(server, info, seed=5, return_distribution=True).json()
        assert default["model"]["version"] == "2" and {a["model"]["version"] for a in answers.values()} == {
            "1",
            "2",
            "3",
        }
        # 1 and 2 are one checkpoint exported twice; 3 is another.
        np.testing.assert_allclose(answers["1"]["distribution"], answers["2"]["distribution"], atol=1e-6)
        assert np.abs(np.subtract(answers["3"]["distribution"], answers["2"]["distribution"])).max() > 1e-3
        missing = plan(server, info, model_version="9")
        assert missing.status_code == 404 and missing.json()["error"]["field"] == "model_version"
        # OIP v2 by version: the path's version answers.
        meta = httpx.get(server.url + "/v2/models/vadv2").json()
        assert meta["versions"] == ["1", "2", "3"]
        assert httpx.get(server.url + "/v2/models/vadv2/versions/3/ready").status_code == 200
        assert httpx.get(server.url + "/v2/models/vadv2/versions/4").status_code == 404
        client = triton_http.InferenceServerClient(server.url.removeprefix("http://"))
        arrays = v2_arrays(info)
        inputs = []
        for name, arr in arrays.items():
            inputs.append(triton_http.InferInput(name, arr.shape, "BOOL" if arr.dtype == bool else "FP32"))
            inputs[-1].set_data_from_numpy(arr)
        by_version = {v: client.infer("vadv2", inputs, model_version=v) for v in ("1", "3")}
        assert by_version["3"].get_response()["model_version"] == "3"
        assert not np.allclose(
            by_version["1"].as_numpy("probabilities"), by_version["3"].as_numpy("probabilities")
        )
        # The SDKs name a version with model_version, over HTTP (binary body) and gRPC alike.
        scene = {
            g["name"]: np.ones((g["default_size"], g["d_model"]), np.float32) for g in info["scene_groups"]
        }
        ego = [22.0, 0.0, 0.0, 0.0, 0.0]
        with PlannerClient(server.url) as sdk:
            assert sdk.plan(scene, ego, model_version="1").model["version"] == "1"
            assert sdk.plan(scene, ego).model["version"] == "2"
            assert sdk.model_info(version="3")["version"] == "3"
        with GrpcPlannerClient(server.grpc_url) as sdk:
            assert sdk.plan(scene, ego, model_version="3").model["version"] == "3"
        for seed in range(12):
            assert plan(server, info, seed=seed).status_code == 200
        summary = wait_for_shadow(server, 12)
        assert summary["primary_version"] == "2" and summary["shadow_version"] == "3"
        # A candidate trained otherwise disagrees somewhere; the figures say how much.
        assert summary["top1_agreement"] < 1 or summary["mean_abs_top1_p_delta"] > 1e-4
        assert 0 <= summary["top5_overlap"] <= 1 and summary["latency_p50_ms"] > 0
        text = httpx.get(server.url + "/metrics").text
        assert 'vadv2_shadow_requests_total{outcome="compared",shadow_version="3"}' in text
        assert 'role="shadow",version="3"' in text
        # Control routes are off by default: tritonclient hears it.
        with pytest.raises(InferenceServerException, match="409|explicit"):
            client.load_model("vadv2")
    finally:
        server.stop()


def v2_arrays(info):
    rng = np.random.default_rng(0)
    arrays = {}
    for g in info["scene_groups"]:
        arrays[f"{g['name']}_tokens"] = rng.normal(size=(2, g["default_size"], g["d_model"])).astype(
            np.float32
        )
        arrays[f"{g['name']}_mask"] = np.ones((2, g["default_size"]), bool)
    arrays["navi"] = np.eye(len(info["navi_classes"]), dtype=np.float32)[[0, 1]]
    arrays["ego_state"] = rng.normal(size=(2, len(info["ego_state_fields"]))).astype(np.float32)
    return arrays


def wait_for_shadow(server, at_least):
    import time

    end = time.monotonic() + 30
    while time.monotonic() < end:
        summary = httpx.get(server.url + "/v2/models/vadv2/shadow").json()
        if summary["compared"] >= at_least:
            return summary
        time.sleep(0.1)
    raise AssertionError(f"the shadow compared fewer than {at_least}: {summary}")


def test_identical_shadow_agrees_fully(tmp_path, exports):
    root = repository(tmp_path, exports, ["1", "2"])
    server = LiveServer(None, model_repository=root, version_policy="specific:1", shadow_version="2")
    try:
        info = httpx.get(server.url + "/model").json()
        for seed in range(10):
            assert plan(server, info, seed=seed).json()["model"]["version"] == "1"
        summary = wait_for_shadow(server, 10)
        assert summary["top1_agreement"] == 1.0 and summary["top5_overlap"] == 1.0
        assert summary["decision_flip_rate"] == 0.0 and summary["mean_abs_top1_p_delta"] < 1e-5
    finally:
        server.stop()


def test_load_swap_and_unload_drop_no_request(tmp_path, exports):
    root = repository(tmp_path, exports, ["1"])
    server = LiveServer(None, model_repository=root, model_control_mode="explicit", control_token=TOKEN)
    client = triton_http.InferenceServerClient(server.url.removeprefix("http://"))
    try:
        info = httpx.get(server.url + "/model").json()
        with pytest.raises(InferenceServerException, match="401"):
            client.load_model("vadv2")  # no token
        with pytest.raises(InferenceServerException, match="401"):
            client.load_model("vadv2", headers={"Authorization": "Bearer wrong"})
        index = client.get_model_repository_index(headers=AUTH)
        assert [(e["name"], e["version"], e["state"]) for e in index] == [("vadv2", "1", "READY")]

        statuses, versions, stop = [], [], threading.Event()

        def drive(seed):
            with httpx.Client(timeout=30) as http:
                while not stop.is_set():
                    r = http.post(server.url + "/plan", json=scene_request(info, seed=seed))
                    statuses.append(r.status_code)
                    if r.status_code == 200:
                        versions.append(r.json()["model"]["version"])

        threads = [threading.Thread(target=drive, args=(s,)) for s in range(4)]
        for t in threads:
            t.start()
        try:
            shutil.copytree(exports["3"], root / "vadv2" / "3")
            client.load_model("vadv2", headers=AUTH)  # latest:1: 3 in, 1 drained and out
            after = len(versions)
            # A version that fails its checks never takes traffic; the served one keeps serving.
            broken = root / "vadv2" / "4"
            shutil.copytree(exports["2"], broken)
            (broken / "planner.onnx").write_bytes(b"not a graph")
            with pytest.raises(InferenceServerException, match="checksum"):
                client.load_model("vadv2", headers=AUTH)
            while len(versions) < after + 8:
                threading.Event().wait(0.05)
        finally:
            stop.set()
            for t in threads:
                t.join()
        assert statuses and set(statuses) == {200}, sorted(set(statuses))
        # Up to one answer per client may still be on its way when the load call returns.
        assert versions[0] == "1" and set(versions[after + 4 :]) == {"3"}
        state = {
            e["version"]: (e["state"], e.get("reason", ""))
            for e in client.get_model_repository_index(headers=AUTH)
        }
        assert state["3"][0] == "READY" and state["1"] == (
            "UNAVAILABLE",
            "not in the version policy latest:1",
        )
        assert state["4"][0] == "UNAVAILABLE" and "checksum" in state["4"][1]
        assert client.is_model_ready("vadv2") and plan(server, info).json()["model"]["version"] == "3"

        client.unload_model("vadv2", headers=AUTH)
        gone = plan(server, info)
        assert gone.status_code == 503 and httpx.get(server.url + "/readyz").status_code == 503
        shutil.rmtree(broken)
        client.load_model("vadv2", headers=AUTH)
        assert plan(server, info).json()["model"]["version"] == "3"
    finally:
        log = server.stop()
    assert "unloaded vadv2 version 1" in log and "Traceback" not in log


def request_from(host):
    return Request({"type": "http", "headers": [], "client": (host, 5000), "method": "POST", "path": "/"})


def test_control_without_a_token_answers_loopback_only(tmp_path):
    settings = Settings.model_construct(control_token=None)
    authorize(request_from("127.0.0.1"), settings)
    authorize(request_from("::1"), settings)
    with pytest.raises(ServiceError) as refused:
        authorize(request_from("10.1.2.3"), settings)
    assert refused.value.status == 403


def test_poll_mode_serves_what_the_repository_holds(tmp_path, exports):
    import time

    root = repository(tmp_path, exports, ["1"])
    server = LiveServer(None, model_repository=root, model_control_mode="poll", repository_poll_s=0.2)
    try:
        info = httpx.get(server.url + "/model").json()
        shutil.copytree(exports["3"], root / "vadv2" / "3")
        end = time.monotonic() + 60
        while plan(server, info).json()["model"]["version"] != "3" and time.monotonic() < end:
            time.sleep(0.2)
        assert [v["version"] for v in httpx.get(server.url + "/model").json()["versions"]] == ["3"]
    finally:
        log = server.stop()
    assert "loaded vadv2 version 3" in log and "unloaded vadv2 version 1" in log
