import asyncio
import json
import socket
import sys

import httpx
import pytest
from vadv2_client.client import _Call
from vadv2_client.loadtest import grpc_outcome, run_closed_grpc, run_closed_raw, run_open_grpc
from vadv2_client.loadtest import main as loadtest


def test_open_and_closed_loop_reports(live_server, tiny_data, tmp_path):
    out = tmp_path / "open.json"
    assert (
        loadtest(
            [
                "--url",
                live_server.url,
                "--mode",
                "open",
                "--sweep",
                "5,20",
                "--duration",
                "2",
                "--payload",
                "binary",
                "--out",
                str(out),
                "--plot",
                str(tmp_path / "open.png"),
            ]
        )
        == 0
    )
    report = json.loads(out.read_text())
    assert [p["level"] for p in report["points"]] == [5.0, 20.0]
    for point in report["points"]:
        assert point["requests"] == int(point["level"] * 2) and point["ok"] == point["requests"]
        assert point["p50_ms"] <= point["p99_ms"] <= point["max_ms"]
        assert point["server"]["inference_planner_mean_ms"] > 0 and "queue_wait_mean_ms" in point["server"]
    assert (tmp_path / "open.png").stat().st_size > 1000
    closed = tmp_path / "closed.json"
    assert (
        loadtest(
            [
                "--url",
                live_server.url,
                "--mode",
                "closed",
                "--concurrency",
                "3",
                "--duration",
                "2",
                "--max-requests",
                "30",
                "--payload",
                "images",
                "--data",
                str(tiny_data),
                "--out",
                str(closed),
            ]
        )
        == 0
    )
    point = json.loads(closed.read_text())["points"][0]
    assert 0 < point["requests"] <= 30 and point["errors"] == {}


def test_refuses_remote_targets():
    assert loadtest(["--url", "http://10.1.2.3:8000", "--duration", "1"]) == 2


def test_plot_without_matplotlib_fails_before_the_sweep(monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # find_spec answers None: not installed

    def no_requests(*args, **kwargs):
        raise AssertionError("the load test started without matplotlib")

    monkeypatch.setattr(httpx, "get", no_requests)
    assert loadtest(["--duration", "1", "--plot", "sweep.png"]) == 2
    assert (
        capsys.readouterr().err
        == 'vadv2-loadtest: error: --plot needs matplotlib: pip install -e "clients[plot]"\n'
    )


def test_raw_client_closed_loop(live_server, tmp_path):
    out = tmp_path / "raw.json"
    args = ["--url", live_server.url, "--mode", "closed", "--client", "raw", "--concurrency", "2"]
    args += ["--duration", "2", "--max-requests", "20", "--payload", "json", "--out", str(out)]
    assert loadtest(args) == 0
    point = json.loads(out.read_text())["points"][0]
    # Both connections stay open for every request and each answer is read whole: 20 of 20 ok.
    assert point["requests"] == point["ok"] == 20 and point["errors"] == {}
    assert sum(point["instances"].values()) == 20
    assert point["server"]["inference_planner_mean_ms"] > 0


def test_raw_client_counts_refusals_and_dead_connections(live_server):
    bad = [_Call(b'{"navi": "fly"}', {"content-type": "application/json"})]
    results, _ = asyncio.run(run_closed_raw(live_server.url, bad, 1, 10.0, 3, 5.0))
    # A 422 keeps the connection: three answers on it, each counted as a client error.
    assert [kind for _, kind, _ in results] == ["4xx"] * 3
    with socket.socket() as sock:  # a port nothing listens on
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    results, _ = asyncio.run(run_closed_raw(f"http://127.0.0.1:{port}", bad, 1, 10.0, 2, 5.0))
    assert [kind for _, kind, _ in results] == ["connection"] * 2


def test_raw_client_runs_closed_loops_only():
    with pytest.raises(SystemExit) as exc:
        loadtest(["--client", "raw", "--mode", "open", "--duration", "1"])
    assert exc.value.code == 2


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--rate", "0"], "--rate: expected a finite number > 0"),
        (["--rate", "nan"], "--rate: expected a finite number > 0"),
        (["--duration", "-1"], "--duration: expected a finite number > 0"),
        (["--timeout", "nan"], "--timeout: expected a finite number > 0"),
        (["--concurrency", "0"], "--concurrency: expected an integer >= 1"),
        (["--max-requests", "0"], "--max-requests: expected an integer >= 1"),
        (["--sweep", "5,x"], "--sweep: expected a number > 0"),
        (["--mode", "closed", "--sweep", "1,1.5"], "--sweep: expected an integer >= 1"),
    ],
)
def test_bad_load_levels_are_usage_errors_before_any_request(argv, message, capsys):
    """(Before: --rate 0 or --duration -1 ran an empty load and exited 0 with NaN percentiles,
    --rate nan and --sweep 1,x were tracebacks after /model had been fetched.)"""
    with pytest.raises(SystemExit) as exit_:
        loadtest(["--url", "http://127.0.0.1:9", *argv])
    assert exit_.value.code == 2
    assert message in capsys.readouterr().err


def test_grpc_transport_closed_and_open_loops(live_server, tmp_path):
    out = tmp_path / "grpc.json"
    args = ["--url", live_server.url, "--transport", "grpc", "--grpc-target", live_server.grpc_url]
    args += ["--mode", "closed", "--concurrency", "2", "--duration", "5", "--max-requests", "12"]
    assert loadtest([*args, "--out", str(out)]) == 0
    report = json.loads(out.read_text())
    assert report["transport"] == "grpc" and report["grpc_target"] == live_server.grpc_url
    point = report["points"][0]
    assert point["requests"] == point["ok"] == 12 and point["errors"] == {}
    # The server's histograms saw the calls, as they see /plan's.
    assert point["server"]["inference_planner_mean_ms"] > 0
    args[args.index("closed")] = "open"
    assert loadtest([*args, "--rate", "10", "--duration", "1", "--payload", "json", "--out", str(out)]) == 0
    point = json.loads(out.read_text())["points"][0]
    assert point["requests"] == point["ok"] == 10


def test_grpc_statuses_count_as_their_http_twins():
    assert grpc_outcome("RESOURCE_EXHAUSTED", True) == grpc_outcome("RESOURCE_EXHAUSTED", False) == "429"
    assert grpc_outcome("UNAVAILABLE", True) == "503" and grpc_outcome("DEADLINE_EXCEEDED", True) == "504"
    # Not sent by the server: the client's own deadline, or no server to talk to.
    assert grpc_outcome("DEADLINE_EXCEEDED", False) == "timeout"
    assert grpc_outcome("UNAVAILABLE", False) == "connection"
    assert grpc_outcome("INVALID_ARGUMENT", True) == grpc_outcome("NOT_FOUND", True) == "4xx"
    assert grpc_outcome("INTERNAL", True) == grpc_outcome("DATA_LOSS", True) == "5xx"


def test_grpc_loops_count_refusals_and_lost_connections(live_server):
    from tritonclient.grpc import service_pb2 as pb

    unknown_model = pb.ModelInferRequest(model_name="other").SerializeToString()
    results, _ = asyncio.run(run_closed_grpc(live_server.grpc_url, [unknown_model], 1, 10.0, 3, 5.0))
    assert [kind for _, kind, _ in results] == ["4xx"] * 3
    with socket.socket() as sock:  # a port nothing listens on
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    results, _ = asyncio.run(run_open_grpc(f"127.0.0.1:{port}", [unknown_model], 20.0, 0.1, 2, 5.0))
    assert [kind for _, kind, _ in results] == ["connection"] * 2


def test_grpc_transport_without_the_extra_names_it(monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "grpc", None)  # import grpc fails: not installed

    def no_requests(*args, **kwargs):
        raise AssertionError("the load test started without grpc")

    monkeypatch.setattr(httpx, "get", no_requests)
    assert loadtest(["--transport", "grpc", "--duration", "1"]) == 2
    assert capsys.readouterr().err == (
        'vadv2-loadtest: error: --transport grpc needs the grpc extra: pip install -e "clients[grpc]"\n'
    )
