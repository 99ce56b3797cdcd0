"""Serving overhead at concurrency 1, with the server and the load generator on a core each.

    python clients/benchmarks/overhead.py [--model-dir service/model_repository/vadv2/9] \
        [--planner-variant fp32] [--duration 10] [--turns 5] [--out runs/overhead.json]

serving.py's concurrency-1 figures run the load generator on the cores of the server and of
onnxruntime's threads, so the client's CPU time counts as the server's. Here vadv2-serve
(onnxruntime with one thread; its decode workers and threads with it) runs on one core and this
process, the load generator, on another, and one scene (the same inputs on every path) is
planned back to back along each path:

  bare onnxruntime: the planner session in this process, one thread, moved onto the server's
    core while it runs (the server idles meanwhile): the limit;
  /plan JSON base64 and /plan safetensors: bare HTTP/1.1 keep-alive (serving.py's --client raw);
  HTTP v2 binary tensors: the planner's tensors as tritonclient.http sends them;
  gRPC ModelInfer: the planner's tensors in raw_input_contents, one prebuilt message over grpc.aio.

The paths take turns (serving.py's in_turns), so the machine's slow spells fall on all alike.
Per path: p50, p99, the ms added over bare's p50, and where the time goes, in means per request:
the server's request time (vadv2_request_duration_seconds), of which its queue wait and planner
run (the other histograms); the rest in the handler is decoding, encoding and the hand-offs to
and from the batcher; client mean minus the server's request time is the transport, the HTTP or
gRPC framework before and after the handler, and the client; client mean minus the server's
planner mean is the path's overhead paired within its own requests, which the planner's speed
swinging between turns (it does on a busy machine) leaves out, unlike p50 minus bare's p50. /plan
paths add the medians of their answers' timings. Targets: gRPC p50 <= bare + 1 ms, /plan safetensors p50 <= bare + 2 ms.
Needs two cores this process may run on (Linux); a benchmark, not a test.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import sys
from pathlib import Path

import httpx
import numpy as np
from serving import Bare, cpu_model, free_port, in_turns, start, stop, wait_ready
from vadv2_client.client import _Call, build_plan_body
from vadv2_client.loadtest import (
    MODEL_INFER,
    grpc_modules,
    run_closed_grpc,
    run_closed_raw,
    scrape,
)

from vadv2.contract.arguments import integer_at_least, positive_number
from vadv2.contract.manifest import Manifest, planner_key
from vadv2.service.settings import default_model_dir

BARE = "bare onnxruntime"
PLAN_JSON = "/plan JSON base64"
PLAN_SAFETENSORS = "/plan safetensors"
V2_BINARY = "HTTP v2 binary tensors"
GRPC = "gRPC ModelInfer"
# Milliseconds a path's p50 may add to bare's.
TARGETS = {GRPC: 1.0, PLAN_SAFETENSORS: 2.0}
SERIES = ("vadv2_request_duration_seconds", "vadv2_queue_wait_seconds", "vadv2_inference_duration_seconds")
V2_TYPES = {np.dtype("float32"): "FP32", np.dtype("bool"): "BOOL"}
PLAN_TIMINGS = ("decode_ms", "queue_ms", "planner_ms", "encode_ms", "total_ms")


def pick_cores(available: set[int], server: int | None, client: int | None) -> tuple[int, int]:
    """(server core, client core): those given, else the lowest two of `available` not taken."""
    free = sorted(available)
    if len(free) < 2:
        raise ValueError(f"needs two cores to pin to; this process may run on {free} only")
    if server is None:
        server = next(c for c in free if c != client)
    if client is None:
        client = next(c for c in free if c != server)
    for flag, core in (("--server-core", server), ("--client-core", client)):
        if core not in available:
            raise ValueError(f"{flag} {core} is not a core this process may run on ({free})")
    if server == client:
        raise ValueError("--server-core and --client-core must differ: the point is a core each")
    return server, client


def pin_process(cores: set[int]) -> None:
    """Every thread of this process onto `cores`: sched_setaffinity moves one thread, and the
    threads numpy and the like started already would stay where they were."""
    for tid in os.listdir("/proc/self/task"):
        with contextlib.suppress(ProcessLookupError):  # a thread that ended meanwhile
            os.sched_setaffinity(int(tid), cores)


@contextlib.contextmanager
def on_core(core: int):
    """The calling thread on `core` for the block (threads started meanwhile go there too)."""
    before = os.sched_getaffinity(0)
    os.sched_setaffinity(0, {core})
    try:
        yield
    finally:
        os.sched_setaffinity(0, before)


def scene_inputs(info: dict, seed: int = 0) -> dict[str, np.ndarray]:
    """One scene as the planner graph's inputs (batch 1) in the served shapes (/model's `info`):
    random tokens (the planner's cost does not depend on their values), every token present,
    the first navi class, 22 m/s."""
    rng = np.random.default_rng(seed)
    tensors = {}
    for g in info["scene_groups"]:
        size = (1, g["default_size"], g["d_model"])
        tensors[f"{g['name']}_tokens"] = rng.normal(size=size).astype(np.float32)
        tensors[f"{g['name']}_mask"] = np.ones(size[:2], bool)
    tensors["navi"] = np.eye(len(info["navi_classes"]), dtype=np.float32)[:1]
    fields = len(info["ego_state_fields"])
    tensors["ego_state"] = np.array([[22.0] + [0.0] * (fields - 1)], np.float32)
    return tensors


def plan_body(info: dict, tensors: dict[str, np.ndarray], binary: bool) -> _Call:
    """The /plan body of the scene `tensors` hold, masks included."""
    scene = {
        g["name"]: (tensors[f"{g['name']}_tokens"][0], tensors[f"{g['name']}_mask"][0])
        for g in info["scene_groups"]
    }
    ego = dict(zip(info["ego_state_fields"], tensors["ego_state"][0].tolist(), strict=True))
    navi = info["navi_classes"][int(tensors["navi"][0].argmax())]
    return build_plan_body(scene=scene, ego_state=ego, navi=navi, binary=binary)


def v2_binary_body(tensors: dict[str, np.ndarray], outputs: list[str]) -> _Call:
    """An HTTP v2 infer body as tritonclient.http's generate_request_body lays it out (compact
    JSON header, then each input's raw bytes in order), every output asked for as binary."""
    header = {
        "inputs": [
            {
                "name": name,
                "shape": list(arr.shape),
                "datatype": V2_TYPES[arr.dtype],
                "parameters": {"binary_data_size": arr.nbytes},
            }
            for name, arr in tensors.items()
        ],
        "outputs": [{"name": name, "parameters": {"binary_data": True}} for name in outputs],
    }
    head = json.dumps(header, separators=(",", ":")).encode()
    body = head + b"".join(np.ascontiguousarray(a).tobytes() for a in tensors.values())
    return _Call(body, {"inference-header-content-length": str(len(head))})


def grpc_infer_request(model: str, tensors: dict[str, np.ndarray]) -> bytes:
    """A serialised ModelInferRequest with the tensors in raw_input_contents; no outputs named,
    so the server answers all of them, as the HTTP v2 body asks."""
    _, pb = grpc_modules()
    req = pb.ModelInferRequest(model_name=model)
    for name, arr in tensors.items():
        req.inputs.add(name=name, datatype=V2_TYPES[arr.dtype], shape=arr.shape)
        req.raw_input_contents.append(np.ascontiguousarray(arr).tobytes())
    return req.SerializeToString()


def top_choices(url: str, v2_path: str, grpc_target: str, bodies: dict, engine: Bare) -> dict[str, int]:
    """The vocabulary index each path ranks first for its one request: equal on all paths when
    they all carry the same scene."""
    grpc, pb = grpc_modules()
    probs = engine.sess.run(["probabilities"], engine.feeds)[0][0]
    out = {BARE: int(probs.argmax())}
    for name in (PLAN_JSON, PLAN_SAFETENSORS):
        r = httpx.post(url + "/plan", content=bodies[name].content, headers=bodies[name].headers)
        r.raise_for_status()
        out[name] = r.json()["trajectories"][0]["index"]
    r = httpx.post(url + v2_path, content=bodies[V2_BINARY].content, headers=bodies[V2_BINARY].headers)
    r.raise_for_status()
    head_len = int(r.headers["inference-header-content-length"])
    offset = head_len
    for t in json.loads(r.content[:head_len])["outputs"]:
        size = t["parameters"]["binary_data_size"]
        if t["name"] == "probabilities":
            out[V2_BINARY] = int(np.frombuffer(r.content[offset : offset + size], "<f4").argmax())
        offset += size
    with grpc.insecure_channel(grpc_target) as channel:
        resp = pb.ModelInferResponse.FromString(channel.unary_unary(MODEL_INFER)(bodies[GRPC], timeout=30))
    raw = resp.raw_output_contents[[o.name for o in resp.outputs].index("probabilities")]
    out[GRPC] = int(np.frombuffer(raw, "<f4").argmax())
    return out


def plan_timings(url: str, body: _Call, n: int = 30) -> dict[str, float]:
    """Medians of the timings /plan reports in its answers (sequential requests)."""
    with httpx.Client() as http:
        got = [http.post(url + "/plan", content=body.content, headers=body.headers).json() for _ in range(n)]
    return {k: float(np.median([g["timings"][k] for g in got])) for k in PLAN_TIMINGS}


class Load:
    """A path's load for in_turns that keeps the client's mean latency and, for a served path
    (`url`), what the server's histograms gained over its turns: the account of where the time
    goes."""

    def __init__(self, run, url: str | None = None):
        self.run, self.url = run, url
        self.deltas: dict[str, float] = {}
        self.client_ms: list[float] = []

    def __call__(self, duration: float) -> tuple[list, float]:
        before = scrape(self.url, SERIES) if self.url else {}
        results, wall = self.run(duration)
        if self.url:
            for key, value in scrape(self.url, SERIES).items():
                self.deltas[key] = self.deltas.get(key, 0.0) + value - before.get(key, 0.0)
        self.client_ms += [t * 1000 for t, kind, _ in results if kind == "ok"]
        return results, wall

    def mean_ms(self, series: str, label: str = "") -> float:
        """Mean ms per observation of `series`, over its label sets that contain `label`."""
        picked = [k for k in self.deltas if k.startswith(series) and label in k]
        total = sum(self.deltas[k] for k in picked if k.endswith("_sum"))
        count = sum(self.deltas[k] for k in picked if k.endswith("_count"))
        return total / count * 1000 if count else float("nan")

    def account(self) -> dict[str, float]:
        client = float(np.mean(self.client_ms)) if self.client_ms else float("nan")
        if self.url is None:
            return {"client_mean_ms": client}
        request = self.mean_ms("vadv2_request_duration_seconds", 'status_class="2xx"')
        queue = self.mean_ms("vadv2_queue_wait_seconds")
        planner = self.mean_ms("vadv2_inference_duration_seconds", 'stage="planner"')
        return {
            "client_mean_ms": client,
            "server_request_mean_ms": request,
            "queue_wait_mean_ms": queue,
            "planner_mean_ms": planner,
            "handler_rest_mean_ms": request - queue - planner,
            "outside_handler_mean_ms": client - request,
            "overhead_mean_ms": client - planner,
        }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model-dir", default=str(default_model_dir()), help="default: the shipped model")
    p.add_argument(
        "--planner-variant",
        default="fp32",
        choices=["fp32", "int8", "int8_rerank"],
        help="the planner graph the server and the bare session run (default fp32)",
    )
    p.add_argument(
        "--duration", type=positive_number, default=10.0, help="seconds per path over all turns (default 10)"
    )
    p.add_argument("--turns", type=integer_at_least(1), default=5, help="turns per path (default 5)")
    p.add_argument("--server-core", type=int, help="the server's core (default: the lowest allowed)")
    p.add_argument("--client-core", type=int, help="the load generator's core (default: the next one)")
    p.add_argument("--out", default="runs/overhead.json", help="JSON figures (default runs/overhead.json)")
    args = p.parse_args()
    key = planner_key(args.planner_variant)
    if key not in Manifest.load(Path(args.model_dir)).files:
        p.error(f"{args.model_dir} has no {args.planner_variant} planner (its manifest lists none)")
    try:
        server_core, client_core = pick_cores(os.sched_getaffinity(0), args.server_core, args.client_core)
        grpc_modules()
    except (ValueError, ImportError) as exc:
        p.error(str(exc))
    port, grpc_port = free_port(), free_port()
    url, grpc_target = f"http://127.0.0.1:{port}", f"127.0.0.1:{grpc_port}"
    cmd = [sys.executable, "-m", "vadv2.service.cli", "--model-dir", args.model_dir, "--port", str(port)]
    cmd += ["--grpc-port", str(grpc_port), "--threads", "1", "--planner-variant", args.planner_variant]
    cmd += ["--log-level", "warning"]
    out = Path(args.out).resolve()
    out.parent.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = start(cmd, env, out.parent / "overhead-server.log", cores={server_core})
    pin_process({client_core})
    try:
        wait_ready(url, proc, "/readyz")
        info = httpx.get(url + "/model").json()
        outputs = [o["name"] for o in httpx.get(f"{url}/v2/models/{info['name']}").json()["outputs"]]
        tensors = scene_inputs(info)
        candidates = np.zeros((1, 0, info["num_waypoints"], 2), np.float32)  # as the server feeds it
        engine = Bare(Path(args.model_dir), key, 1, {**tensors, "candidates": candidates})
        v2_path = f"/v2/models/{info['name']}/infer"
        bodies = {
            PLAN_JSON: plan_body(info, tensors, binary=False),
            PLAN_SAFETENSORS: plan_body(info, tensors, binary=True),
            V2_BINARY: v2_binary_body(tensors, outputs),
            GRPC: grpc_infer_request(info["name"], tensors),
        }
        tops = top_choices(url, v2_path, grpc_target, bodies, engine)
        if len(set(tops.values())) != 1:
            raise SystemExit(f"overhead.py: the paths rank different plans first: {tops}")

        def bare(duration: float) -> tuple[list, float]:
            with on_core(server_core):
                return engine.closed(duration)

        def http(path: str, body: _Call):
            return lambda d: asyncio.run(run_closed_raw(url, [body], 1, d, 10**6, 30.0, path=path))

        def grpc(d: float):
            return asyncio.run(run_closed_grpc(grpc_target, [bodies[GRPC]], 1, d, 10**6, 30.0))

        loads = {
            BARE: Load(bare),
            PLAN_JSON: Load(http("/plan", bodies[PLAN_JSON]), url),
            PLAN_SAFETENSORS: Load(http("/plan", bodies[PLAN_SAFETENSORS]), url),
            V2_BINARY: Load(http(v2_path, bodies[V2_BINARY]), url),
            GRPC: Load(grpc, url),
        }
        summaries = in_turns(loads, args.duration, args.turns, None)
        failed = {name: s["errors"] for name, s in summaries.items() if s["errors"]}
        if failed:  # a refused or lost request would leave the path's figures about something else
            raise SystemExit(
                f"overhead.py: requests failed: {failed} (the server's log: overhead-server.log beside --out)"
            )
        timings = {name: plan_timings(url, bodies[name]) for name in (PLAN_JSON, PLAN_SAFETENSORS)}
    finally:
        stop(proc)
    return report(args, summaries, loads, timings, (server_core, client_core), out)


def report(args, summaries: dict, loads: dict, timings: dict, cores: tuple[int, int], out: Path) -> int:
    cpu = cpu_model()
    bare = summaries[BARE]["p50_ms"]
    paths = {}
    for name, s in summaries.items():
        paths[name] = {**s, "added_p50_ms": s["p50_ms"] - bare, "account": loads[name].account()}
        if name in timings:
            paths[name]["plan_timings_median"] = timings[name]
    targets = {
        name: {
            "limit_ms": limit,
            "added_p50_ms": paths[name]["added_p50_ms"],
            "overhead_mean_ms": paths[name]["account"]["overhead_mean_ms"],
        }
        for name, limit in TARGETS.items()
    }
    for t in targets.values():
        t["met"] = bool(t["added_p50_ms"] <= t["limit_ms"])
    print(
        f"CPU: {cpu}; vadv2-serve (onnxruntime 1 thread) on core {cores[0]}, the load generator on "
        f"core {cores[1]}; planner {args.planner_variant}; concurrency 1, {args.turns} turns of "
        f"{args.duration / args.turns:.1f} s per path"
    )
    print(
        f"{'path':<24} {'p50 ms':>7} {'p99 ms':>7} {'+ bare':>7}  {'target':<13} | means, ms: "
        f"{'client':>6} {'server':>6} {'queue':>6} {'planner':>7} {'handler rest':>12} {'outside':>7} "
        f"{'- planner':>9}"
    )
    for name, r in paths.items():
        target = ""
        if name in targets:
            t = targets[name]
            target = f"<= +{t['limit_ms']:g} {'pass' if t['met'] else 'MISS'}"
        a = r["account"]
        if name == BARE:  # the graph alone: all of its time is the planner's
            cells = f"{a['client_mean_ms']:>6.2f} {'':>6} {'':>6} {a['client_mean_ms']:>7.2f}"
        else:
            cells = (
                f"{a['client_mean_ms']:>6.2f} {a['server_request_mean_ms']:>6.2f} "
                f"{a['queue_wait_mean_ms']:>6.2f} {a['planner_mean_ms']:>7.2f} "
                f"{a['handler_rest_mean_ms']:>12.2f} {a['outside_handler_mean_ms']:>7.2f} "
                f"{a['overhead_mean_ms']:>+9.2f}"
            )
        print(
            f"{name:<24} {r['p50_ms']:>7.2f} {r['p99_ms']:>7.2f} {r['added_p50_ms']:>+7.2f}  {target:<13} | "
            f"{'':>10} {cells}"
        )
        if "plan_timings_median" in r:
            cells = ", ".join(f"{k[:-3]} {v:.2f}" for k, v in r["plan_timings_median"].items())
            print(f"{'':<24}   its answers' timings (medians, ms): {cells}")
    figures = {
        "cpu_model": cpu,
        "cores": {"server": cores[0], "client": cores[1]},
        "onnxruntime_threads": 1,
        "planner_variant": args.planner_variant,
        "duration_s": args.duration,
        "turns": args.turns,
        "paths": paths,
        "targets": targets,
    }
    out.write_text(json.dumps(figures, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
