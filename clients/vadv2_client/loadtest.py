"""`vadv2-loadtest`: load a vadv2-serve endpoint and report latency percentiles honestly.

    vadv2-loadtest --mode open --rate 20 --duration 30            # fixed arrival rate
    vadv2-loadtest --mode closed --concurrency 4 --duration 30    # fixed concurrency
    vadv2-loadtest --mode open --sweep 5,10,20,40 --out runs/sweep.json --plot runs/sweep.png
    vadv2-loadtest --transport grpc --grpc-target 127.0.0.1:8001 --mode closed --concurrency 4

Open loop measures each request from its *scheduled* send time, so a slow server cannot hide its
queueing by slowing the sender (no coordinated omission). Runs are bounded by --duration and
--max-requests, and target loopback unless --allow-remote. Payloads: the binary (safetensors) or
JSON encoded scene, or sensor images; with --data, images are real recorded frames from vadv2-data
shards. Encoded-scene tokens are random with the served shapes: the planner's cost does not depend
on their values. With --transport grpc the same bodies go to the `<model>_plan` model's ModelInfer
(needs the `grpc` extra); the model description and the server's metrics still come from --url.
"""

from __future__ import annotations

import argparse
import asyncio
import importlib.util
import json
import math
import re
import sys
import time
from collections.abc import Awaitable, Callable
from pathlib import Path
from urllib.parse import urlparse

import httpx
import numpy as np

from .client import build_plan_body

PERCENTILES = (50, 90, 95, 99, 99.9)
SERVER_SERIES = ("vadv2_queue_wait_seconds", "vadv2_inference_duration_seconds")
GRPC_EXTRA = '--transport grpc needs the grpc extra: pip install -e "clients[grpc]"'
MODEL_INFER = "/inference.GRPCInferenceService/ModelInfer"
# The HTTP status each gRPC status stands for in the server's mapping (service/grpc_v2.py), so
# both transports are counted alike.
GRPC_STATUS = {
    "OK": 200,
    "INVALID_ARGUMENT": 422,
    "NOT_FOUND": 404,
    "RESOURCE_EXHAUSTED": 429,
    "UNAVAILABLE": 503,
    "DEADLINE_EXCEEDED": 504,
    "INTERNAL": 500,
}


def make_payloads(info: dict, kind: str, data: str | None, count: int = 16, seed: int = 0) -> list:
    rng = np.random.default_rng(seed)
    ego = dict(
        zip(info["ego_state_fields"], [22.0] + [0.0] * (len(info["ego_state_fields"]) - 1), strict=True)
    )
    if kind == "images":
        frames = (
            recorded_frames(data, info["image_shape"], count)
            if data
            else [rng.integers(0, 256, info["image_shape"], dtype=np.uint8) for _ in range(count)]
        )
        return [build_plan_body(images=f, ego_state=ego, binary=True) for f in frames]
    binary = kind == "binary"
    payloads = []
    for _ in range(count):
        scene = {
            g["name"]: rng.normal(size=(g["default_size"], g["d_model"])).astype(np.float32)
            for g in info["scene_groups"]
        }
        payloads.append(build_plan_body(scene=scene, ego_state=ego, binary=binary))
    return payloads


def recorded_frames(data: str, shape: list[int], count: int) -> list[np.ndarray]:
    """Sensor stacks from the first shard of a vadv2-data folder (numpy only, no torch)."""
    shards = sorted(Path(data).glob("test-*.npz")) or sorted(Path(data).glob("*.npz"))
    if not shards:
        raise FileNotFoundError(f"no .npz shards in {data}")
    with np.load(shards[0], allow_pickle=False) as shard:
        frames, index = shard["frames"], shard["frame_index"]
    if list(frames.shape[1:]) != shape[1:]:
        raise ValueError(f"recorded frames are {list(frames.shape[1:])}, the model wants {shape[1:]}")
    h = shape[0]
    picks = index[np.linspace(0, len(index) - 1, count).astype(int)]
    return [np.ascontiguousarray(frames[i - h + 1 : i + 1]) for i in picks]


def scrape(url: str, series: tuple[str, ...] = SERVER_SERIES) -> dict[str, float]:
    """Sums and counts of the server-side histograms (for a before/after difference)."""
    text = httpx.get(url + "/metrics", timeout=5).text
    out: dict[str, float] = {}
    for name in series:
        # Label values are quoted and may hold braces: route="/v2/models/{name}/infer".
        for m in re.finditer(rf'^{name}_(sum|count)(\{{(?:"[^"]*"|[^}}"])*\}})? ([0-9.e+-]+)$', text, re.M):
            key = f"{name}{m.group(2) or ''}_{m.group(1)}"
            out[key] = out.get(key, 0.0) + float(m.group(3))
    return out


def server_breakdown(before: dict, after: dict) -> dict[str, float]:
    """Mean ms per observation of each server series over the run: queue_wait_mean_ms (per
    request), inference_<stage>_mean_ms (per batch)."""
    totals: dict[str, list[float]] = {}  # name -> [seconds, observations], over model versions
    for key in after:
        if key.endswith("_sum"):
            base = key[: -len("_sum")]
            name = (
                re.sub(
                    r'\{stage="(\w+)"\}',
                    r"_\1",
                    re.sub(r'model_version="[^"]*",?', "", base).replace("{}", ""),
                )
                .replace("vadv2_", "")
                .replace("_duration", "")
                .replace("_seconds", "")
            )
            total = totals.setdefault(name, [0.0, 0.0])
            total[0] += after[key] - before.get(key, 0)
            total[1] += after.get(base + "_count", 0) - before.get(base + "_count", 0)
    return {name + "_mean_ms": s / n * 1000 for name, (s, n) in totals.items() if n > 0}


def outcome(status: int) -> str:
    """How a response is counted: ok, the overload/deadline statuses by number, others by class."""
    return "ok" if status == 200 else str(status) if status in (429, 503, 504) else f"{status // 100}xx"


async def _one(
    http: httpx.AsyncClient,
    url: str,
    payload,
    start: float,
    results: list,
    timeout: float,
    on_response: Callable[[httpx.Response], None] | None = None,
) -> None:
    instance = None
    try:
        r = await http.post(url + "/plan", content=payload.content, headers=payload.headers, timeout=timeout)
        if on_response is not None:
            on_response(r)
        instance = r.headers.get("x-vadv2-instance")
        kind = outcome(r.status_code)
    except httpx.TimeoutException:
        kind = "timeout"
    except httpx.TransportError:
        kind = "connection"
    results.append((time.perf_counter() - start, kind, instance))


async def run_open(
    url: str,
    payloads: list,
    rate: float,
    duration: float,
    max_requests: int,
    timeout: float,
    on_response: Callable[[httpx.Response], None] | None = None,
) -> tuple[list, float]:
    """`on_response` sees every response, for what the counts by status leave out (headers)."""
    results: list = []
    n = min(int(rate * duration), max_requests)
    async with httpx.AsyncClient(limits=httpx.Limits(max_connections=1000)) as http:

        def send(i: int, scheduled: float):
            return _one(http, url, payloads[i % len(payloads)], scheduled, results, timeout, on_response)

        return results, await _arrivals(rate, n, send)


async def _arrivals(rate: float, n: int, send: Callable[[int, float], Awaitable[None]]) -> float:
    """Starts send(i, scheduled time) for i < n at `rate` per second, whatever the answers do, and
    returns the wall time once all have finished."""
    t0 = time.perf_counter()
    tasks = []
    for i in range(n):
        scheduled = t0 + i / rate
        delay = scheduled - time.perf_counter()
        if delay > 0:
            await asyncio.sleep(delay)
        tasks.append(asyncio.create_task(send(i, scheduled)))
    await asyncio.gather(*tasks)
    return time.perf_counter() - t0


async def run_closed(
    url: str, payloads: list, concurrency: int, duration: float, max_requests: int, timeout: float
) -> tuple[list, float]:
    results: list = []
    counter = iter(range(max_requests))
    async with httpx.AsyncClient(limits=httpx.Limits(max_connections=concurrency)) as http:
        t0 = time.perf_counter()

        async def worker() -> None:
            for i in counter:
                if time.perf_counter() - t0 > duration:
                    return
                await _one(http, url, payloads[i % len(payloads)], time.perf_counter(), results, timeout)

        await asyncio.gather(*(worker() for _ in range(concurrency)))
        return results, time.perf_counter() - t0


async def run_closed_raw(
    url: str,
    payloads: list,
    concurrency: int,
    duration: float,
    max_requests: int,
    timeout: float,
    path: str = "/plan",
) -> tuple[list, float]:
    """The closed loop over bare HTTP/1.1 keep-alive connections (asyncio streams, each request's
    bytes built once, the response read by its Content-Length): what the server costs without an
    HTTP client library's own per-request work. A timed-out or broken connection is counted and
    replaced."""
    where = urlparse(url)
    requests = [
        b"".join(
            [
                f"POST {path} HTTP/1.1\r\nhost: {where.netloc}\r\ncontent-length: {len(p.content)}\r\n".encode(),
                *(f"{k}: {v}\r\n".encode() for k, v in p.headers.items()),
                b"\r\n",
                p.content,
            ]
        )
        for p in payloads
    ]
    results: list = []
    t0 = time.perf_counter()

    async def worker(first: int) -> None:
        conn: tuple[asyncio.StreamReader, asyncio.StreamWriter] | None = None
        try:
            for i in range(first, max_requests, concurrency):
                if time.perf_counter() - t0 > duration:
                    return
                start, instance = time.perf_counter(), None
                try:
                    if conn is None:
                        conn = await asyncio.open_connection(where.hostname, where.port)
                    conn[1].write(requests[i % len(requests)])
                    status, instance = await asyncio.wait_for(_read_response(conn[0]), timeout)
                    kind = outcome(status)
                except (TimeoutError, OSError, asyncio.IncompleteReadError, ValueError, IndexError) as exc:
                    kind = "timeout" if isinstance(exc, TimeoutError) else "connection"
                    if conn is not None:
                        conn[1].close()
                    conn = None
                results.append((time.perf_counter() - start, kind, instance))
        finally:
            if conn is not None:
                conn[1].close()

    await asyncio.gather(*(worker(i) for i in range(concurrency)))
    return results, time.perf_counter() - t0


async def _read_response(reader: asyncio.StreamReader) -> tuple[int, str | None]:
    """(status, x-vadv2-instance) of one response; the body is read and dropped."""
    status = int((await reader.readline()).split()[1])
    length, instance = 0, None
    while (line := await reader.readline()) not in (b"\r\n", b""):
        name, _, value = line.partition(b":")
        name = name.strip().lower()
        if name == b"content-length":
            length = int(value)
        elif name == b"x-vadv2-instance":
            instance = value.strip().decode()
    await reader.readexactly(length)
    return status, instance


def grpc_modules():
    """grpc and the protocol's messages, imported only when gRPC is asked for: they are the
    `grpc` extra, which the HTTP load test does without."""
    try:
        import grpc
        from tritonclient.grpc import service_pb2
    except ImportError:
        raise ImportError(GRPC_EXTRA) from None
    return grpc, service_pb2


def grpc_plan_requests(payloads: list, model: str) -> list[bytes]:
    """Each /plan body as a serialised ModelInferRequest to `<model>_plan` (one BYTES element:
    4-byte little-endian length, then the body), built once so the loop only sends bytes."""
    _, pb = grpc_modules()
    out = []
    for p in payloads:
        req = pb.ModelInferRequest(model_name=f"{model}_plan")
        req.inputs.add(name="request", datatype="BYTES", shape=[1])
        req.raw_input_contents.append(len(p.content).to_bytes(4, "little") + p.content)
        req.parameters["content_type"].string_param = p.headers["content-type"]
        out.append(req.SerializeToString())
    return out


def grpc_outcome(code: str, from_server: bool) -> str:
    """How a gRPC status (its name) is counted: as its HTTP twin would be. A DEADLINE_EXCEEDED
    or UNAVAILABLE that the server did not send (no vadv2-error-type in the trailers) is the
    client's own timeout or a lost connection, as on HTTP."""
    if not from_server and code == "DEADLINE_EXCEEDED":
        return "timeout"
    if not from_server and code in ("UNAVAILABLE", "CANCELLED"):
        return "connection"
    return outcome(GRPC_STATUS.get(code, 500))


def _grpc_channel(target: str):
    grpc, _ = grpc_modules()
    options = [("grpc.max_receive_message_length", -1), ("grpc.max_send_message_length", -1)]
    return grpc.aio.insecure_channel(target, options=options)


async def _one_grpc(
    call,
    request: bytes,
    start: float,
    results: list,
    timeout: float,
    on_error: Callable[[str, dict], None] | None = None,
) -> None:
    try:
        await call(request, timeout=timeout)
        kind = "ok"
    except Exception as exc:  # grpc's own error type, looked up once there is one
        if not isinstance(exc, grpc_modules()[0].aio.AioRpcError):
            raise
        trailers = dict(exc.trailing_metadata() or ())
        kind = grpc_outcome(exc.code().name, "vadv2-error-type" in trailers)
        if on_error is not None:
            on_error(kind, trailers)
    results.append((time.perf_counter() - start, kind, None))


async def run_open_grpc(
    target: str,
    requests: list[bytes],
    rate: float,
    duration: float,
    max_requests: int,
    timeout: float,
    on_error: Callable[[str, dict], None] | None = None,
) -> tuple[list, float]:
    """run_open over one gRPC channel: serialised ModelInferRequests, sent as they are.
    `on_error` sees each failed call's outcome and trailing metadata (retry-after, say)."""
    results: list = []
    n = min(int(rate * duration), max_requests)
    async with _grpc_channel(target) as channel:
        call = channel.unary_unary(MODEL_INFER)  # no serialisers: bytes in, bytes out

        def send(i: int, scheduled: float):
            return _one_grpc(call, requests[i % len(requests)], scheduled, results, timeout, on_error)

        return results, await _arrivals(rate, n, send)


async def run_closed_grpc(
    target: str, requests: list[bytes], concurrency: int, duration: float, max_requests: int, timeout: float
) -> tuple[list, float]:
    """run_closed over one gRPC channel (HTTP/2 streams side by side on one connection)."""
    results: list = []
    counter = iter(range(max_requests))
    async with _grpc_channel(target) as channel:
        call = channel.unary_unary(MODEL_INFER)
        t0 = time.perf_counter()

        async def worker() -> None:
            for i in counter:
                if time.perf_counter() - t0 > duration:
                    return
                await _one_grpc(call, requests[i % len(requests)], time.perf_counter(), results, timeout)

        await asyncio.gather(*(worker() for _ in range(concurrency)))
        return results, time.perf_counter() - t0


def summarize(results: list, wall: float, offered: float | None) -> dict:
    lat = np.array([t for t, k, _ in results if k == "ok"]) * 1000
    errors: dict[str, int] = {}
    instances: dict[str, int] = {}  # answers per serving process (x-vadv2-instance), to see the spread
    for _, k, inst in results:
        if k != "ok":
            errors[k] = errors.get(k, 0) + 1
        if inst is not None:
            instances[inst] = instances.get(inst, 0) + 1
    out = {
        "requests": len(results),
        "ok": int(len(lat)),
        "errors": errors,
        "wall_s": wall,
        "throughput_rps": len(lat) / wall if wall > 0 else 0.0,
        "offered_rps": offered,
        "instances": instances,
    }
    if len(lat):
        out.update({f"p{p:g}_ms": float(np.percentile(lat, p)) for p in PERCENTILES})
        out["max_ms"] = float(lat.max())
    return out


def run_point(args, payloads: list, level: float) -> dict:
    before = scrape(args.url)
    if args.transport == "grpc":
        run, n = (run_open_grpc, level) if args.mode == "open" else (run_closed_grpc, int(level))
        results, wall = asyncio.run(
            run(args.grpc_target, payloads, n, args.duration, args.max_requests, args.timeout)
        )
    elif args.mode == "open":
        results, wall = asyncio.run(
            run_open(args.url, payloads, level, args.duration, args.max_requests, args.timeout)
        )
    else:
        closed = run_closed_raw if args.client == "raw" else run_closed
        results, wall = asyncio.run(
            closed(args.url, payloads, int(level), args.duration, args.max_requests, args.timeout)
        )
    report = summarize(results, wall, level if args.mode == "open" else None)
    report.update(level=level, server=server_breakdown(before, scrape(args.url)))
    return report


def plot(points: list[dict], mode: str, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4), dpi=110)
    x = [p["level"] for p in points]
    for q in ("p50", "p90", "p99", "p99.9"):
        ax.plot(x, [p.get(f"{q}_ms", np.nan) for p in points], "-o", label=q)
    ax.set(
        xlabel="offered load (req/s)" if mode == "open" else "concurrency",
        ylabel="latency (ms)",
        yscale="log",
        title="vadv2-serve latency vs load",
    )
    ax.legend()
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


# The server's command lines share vadv2.contract.arguments; the SDK installs without the server
# packages, so its one command line checks its few numbers here.
def _positive(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {text!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"expected a finite number > 0, got {text!r}")
    return value


def _count(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {value}")
    return value


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="vadv2-loadtest", description=__doc__.split("\n\n")[0])
    p.add_argument("--url", default="http://127.0.0.1:8000", help="service base URL (default loopback :8000)")
    p.add_argument(
        "--mode", choices=["open", "closed"], default="open", help="fixed arrival rate or fixed concurrency"
    )
    p.add_argument("--rate", type=_positive, default=10.0, help="open loop: requests per second (default 10)")
    p.add_argument(
        "--concurrency", type=_count, default=4, help="closed loop: requests in flight (default 4)"
    )
    p.add_argument("--sweep", help="comma-separated rates (open) or concurrencies (closed) to run in turn")
    p.add_argument("--duration", type=_positive, default=20.0, help="seconds per load level (default 20)")
    p.add_argument("--max-requests", type=_count, default=100_000, help="request cap per load level")
    p.add_argument(
        "--payload",
        choices=["binary", "json", "images"],
        default="binary",
        help="request kind (default binary)",
    )
    p.add_argument("--data", help="vadv2-data folder: image payloads from its recorded frames")
    p.add_argument("--timeout", type=_positive, default=10.0, help="per-request client timeout, seconds")
    p.add_argument("--out", help="write the JSON report here")
    p.add_argument("--plot", help="write a latency-vs-load PNG here (needs the plot extra: matplotlib)")
    p.add_argument("--allow-remote", action="store_true", help="allow a non-loopback target")
    p.add_argument(
        "--client",
        choices=["httpx", "raw"],
        default="httpx",
        help="closed loop: httpx (as the SDK) or bare HTTP/1.1 keep-alive connections, which leave the "
        "client library's own per-request cost out of the figures (default httpx)",
    )
    p.add_argument(
        "--transport",
        choices=["http", "grpc"],
        default="http",
        help="POST /plan, or the same bodies as gRPC ModelInfer calls to the <model>_plan model "
        "(needs the grpc extra; default http)",
    )
    p.add_argument(
        "--grpc-target", default="127.0.0.1:8001", help="--transport grpc: host:port (default loopback :8001)"
    )
    args = p.parse_args(argv)
    if args.client == "raw" and args.mode == "open":
        p.error("--client raw runs closed loops only (--mode closed)")
    if args.client == "raw" and args.transport == "grpc":
        p.error("--client raw is an HTTP client; --transport grpc sends prebuilt messages already")
    try:
        level_type = _positive if args.mode == "open" else _count
        levels = (
            [level_type(v) for v in args.sweep.split(",")]
            if args.sweep
            else [args.rate if args.mode == "open" else args.concurrency]
        )
    except argparse.ArgumentTypeError as exc:
        p.error(f"argument --sweep: {exc}")
    # Checked now, not when the plot is drawn: that is after the whole sweep has run.
    if args.plot and importlib.util.find_spec("matplotlib") is None:
        print(
            'vadv2-loadtest: error: --plot needs matplotlib: pip install -e "clients[plot]"', file=sys.stderr
        )
        return 2
    if args.transport == "grpc":
        try:
            grpc_modules()
        except ImportError as exc:
            print(f"vadv2-loadtest: error: {exc}", file=sys.stderr)
            return 2
    hosts = [urlparse(args.url).hostname or ""]
    if args.transport == "grpc":
        hosts.append(urlparse(f"//{args.grpc_target}").hostname or "")
    for host in hosts:
        if not args.allow_remote and host not in ("127.0.0.1", "localhost", "::1"):
            print(
                f"vadv2-loadtest: error: {host} is not loopback; pass --allow-remote to load it",
                file=sys.stderr,
            )
            return 2
    try:
        info = httpx.get(args.url + "/model", timeout=5).json()
        payloads = make_payloads(info, args.payload, args.data)
        if args.transport == "grpc":
            payloads = grpc_plan_requests(payloads, info["name"])
    except (httpx.HTTPError, OSError, ValueError, KeyError) as exc:
        print(f"vadv2-loadtest: error: {exc}", file=sys.stderr)
        return 2
    points = []
    for level in levels:
        point = run_point(args, payloads, level)
        points.append(point)
        pct = " ".join(f"p{q:g}={point.get(f'p{q:g}_ms', float('nan')):.1f}" for q in PERCENTILES)
        print(
            f"{args.mode} {level:g}: {point['throughput_rps']:.1f} req/s ok, {pct} max={point.get('max_ms', float('nan')):.1f} ms, "
            f"errors {point['errors']}, instances {point['instances']}, server {json.dumps({k: round(v, 2) for k, v in point['server'].items()})}"
        )
    report = {
        "url": args.url,
        "mode": args.mode,
        "payload": args.payload,
        "client": args.client,
        "transport": args.transport,
        **({"grpc_target": args.grpc_target} if args.transport == "grpc" else {}),
        "duration_s": args.duration,
        "points": points,
    }
    for path in (args.out, args.plot):
        if path:
            Path(path).parent.mkdir(parents=True, exist_ok=True)
    if args.out:
        Path(args.out).write_text(json.dumps(report, indent=2))
    if args.plot:
        plot(points, args.mode, args.plot)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
