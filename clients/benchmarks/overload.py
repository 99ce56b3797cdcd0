"""Overload benchmark: does admission refuse at the door (429) rather than time out (504)?

    python clients/benchmarks/overload.py [--duration 60] [--out runs/overload.json]

Starts vadv2-serve with the shipped model and default settings on a free loopback port, measures
its saturation rate (closed loop), then offers open loops at 2x and 4x that rate, half of it over
HTTP and half over gRPC (--grpc-share) on the server's one queue. Per load it
prints the counts by status, whether every 429/503 carried Retry-After, the share of admitted
requests (those not refused with 429/503) that missed their deadline (504), and p50/p99 of the
200s. A benchmark, not a test: the figures depend on the machine, whose CPU is printed with them.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import sys
from pathlib import Path

import httpx
from serving import cpu_model, free_port, start, stop, wait_ready
from vadv2_client.loadtest import (
    grpc_plan_requests,
    make_payloads,
    run_closed,
    run_open,
    run_open_grpc,
    summarize,
)

from vadv2.contract.arguments import integer_at_least, positive_number
from vadv2.service.settings import default_model_dir


def open_loop(url: str, grpc_target: str, payloads: list, rate: float, grpc_share: float, duration: float):
    """HTTP /plan at (1 - grpc_share) x rate and gRPC (the same bodies, to `<model>_plan`) at
    grpc_share x rate, side by side on the server's one queue -> figures per transport and all."""
    refusals = {"with_retry_after": 0, "without_retry_after": 0}

    def check(r: httpx.Response) -> None:
        if r.status_code in (429, 503):
            refusals["with_retry_after" if "retry-after" in r.headers else "without_retry_after"] += 1

    def check_grpc(kind: str, trailers: dict) -> None:
        if kind in ("429", "503"):
            refusals["with_retry_after" if "retry-after" in trailers else "without_retry_after"] += 1

    async def both():
        loops = []
        if grpc_share < 1:
            loops.append(
                run_open(url, payloads, (1 - grpc_share) * rate, duration, 10**6, 30.0, on_response=check)
            )
        if grpc_share > 0:
            requests = grpc_plan_requests(payloads, "vadv2")
            loops.append(
                run_open_grpc(
                    grpc_target, requests, grpc_share * rate, duration, 10**6, 30.0, on_error=check_grpc
                )
            )
        return await asyncio.gather(*loops)

    runs = asyncio.run(both())
    names = (["http"] if grpc_share < 1 else []) + (["grpc"] if grpc_share > 0 else [])
    results = [r for rs, _ in runs for r in rs]
    out = figures(results, max(w for _, w in runs), rate)
    out["refusals_all_with_retry_after"] = refusals["without_retry_after"] == 0
    out["refusals"] = refusals
    out["by_transport"] = {n: figures(rs, w, None) for n, (rs, w) in zip(names, runs, strict=True)}
    return out


def figures(results: list, wall: float, rate: float | None) -> dict:
    s = summarize(results, wall, rate)
    counts = {"200": s["ok"], **{k: s["errors"].get(k, 0) for k in ("429", "503", "504")}}
    counts["other"] = s["requests"] - sum(counts.values())
    admitted = s["requests"] - counts["429"] - counts["503"]
    return {
        "offered_rps": rate,
        "requests": s["requests"],
        "counts": counts,
        "errors": s["errors"],
        "admitted": admitted,
        "admitted_missed_deadline": counts["504"] / admitted if admitted else 0.0,
        "p50_ms": s.get("p50_ms"),
        "p99_ms": s.get("p99_ms"),
        "throughput_rps": s["throughput_rps"],
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model-dir", default=str(default_model_dir()), help="default: the shipped model")
    p.add_argument(
        "--duration", type=positive_number, default=60.0, help="seconds per open loop (default 60)"
    )
    p.add_argument(
        "--saturation-s", type=positive_number, default=15.0, help="seconds of the closed loop (default 15)"
    )
    p.add_argument("--concurrency", type=integer_at_least(1), default=4, help="closed loop (default 4)")
    p.add_argument(
        "--grpc-share",
        type=float,
        default=0.5,
        help="share of the offered load sent over gRPC, the rest over HTTP, on one queue (default 0.5)",
    )
    p.add_argument("--out", default="runs/overload.json", help="JSON figures (default runs/overload.json)")
    args = p.parse_args()
    if not 0 <= args.grpc_share <= 1:
        p.error("--grpc-share must lie in [0, 1]")
    port, grpc_port = free_port(), free_port()
    url = f"http://127.0.0.1:{port}"
    out = Path(args.out).resolve()
    out.parent.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, "-m", "vadv2.service.cli", "--model-dir", args.model_dir, "--port", str(port)]
    cmd += ["--grpc-port", str(grpc_port)]
    proc = start([*cmd, "--log-level", "warning"], None, out.with_suffix(".log"))
    try:
        wait_ready(url, proc, "/readyz")
        payloads = make_payloads(httpx.get(url + "/model").json(), "binary", None)
        closed, wall = asyncio.run(
            run_closed(url, payloads, args.concurrency, args.saturation_s, 10**6, 30.0)
        )
        saturation = summarize(closed, wall, None)["throughput_rps"]
        target = f"127.0.0.1:{grpc_port}"
        loads = {
            f"{x}x": open_loop(url, target, payloads, x * saturation, args.grpc_share, args.duration)
            for x in (2, 4)
        }
    finally:
        stop(proc)
    cpu = cpu_model()
    print(f"CPU: {cpu} ({os.cpu_count()} cores); model {args.model_dir}")
    print(f"saturation (closed loop, concurrency {args.concurrency}): {saturation:.1f} req/s")
    for name, r in loads.items():
        c = r["counts"]
        print(
            f"{name}: offered {r['offered_rps']:.1f} req/s, {r['requests']} requests: "
            f"200 {c['200']}, 429 {c['429']}, 503 {c['503']}, 504 {c['504']}, other {c['other']}; "
            f"every 429/503 with Retry-After: {r['refusals_all_with_retry_after']}; "
            f"admitted that missed the deadline: {100 * r['admitted_missed_deadline']:.2f} % "
            f"({c['504']} of {r['admitted']}); 200s p50 {r['p50_ms'] or float('nan'):.0f} ms, "
            f"p99 {r['p99_ms'] or float('nan'):.0f} ms; "
            + ", ".join(
                f"{t}: 200 {f['counts']['200']}, 429 {f['counts']['429']}, 504 {f['counts']['504']}"
                for t, f in r["by_transport"].items()
            )
        )
    report = {
        "cpu": cpu,
        "model_dir": args.model_dir,
        "duration_s": args.duration,
        "grpc_share": args.grpc_share,
    }
    report.update(saturation_rps=saturation, loads=loads)
    out.write_text(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
