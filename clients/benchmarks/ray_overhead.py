"""Ray Serve overhead: the same app served by vadv2-serve (one process) and by Ray Serve, loaded
identically at low load (one request in flight), then N replicas at N in flight.

    python clients/benchmarks/ray_overhead.py --model-dir service/model_repository/vadv2/2 --out ray.json

Each server gets the same CPU budget per replica (--threads onnxruntime threads). The overhead is
Ray's p50 minus vadv2-serve's p50 at concurrency 1: the extra hop through Ray's proxy and router.
Needs the ray extra; `serve run` binds Ray's default port 8000, so keep it free. A benchmark, not
a test.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import httpx
from serving import wait_ready
from vadv2_client.loadtest import make_payloads, run_closed, summarize

RAY_URL = "http://127.0.0.1:8000"


def measure(url: str, concurrency: int, duration: float) -> dict:
    info = httpx.get(url + "/model", timeout=10).json()
    payloads = make_payloads(info, "binary", None)
    asyncio.run(run_closed(url, payloads, concurrency, 3.0, 10**6, 30.0))  # warm connections and caches
    return summarize(*asyncio.run(run_closed(url, payloads, concurrency, duration, 10**6, 30.0)), None)


def stop(proc: subprocess.Popen) -> None:
    proc.send_signal(signal.SIGINT)  # `serve run` shuts its Ray cluster down on Ctrl-C
    try:
        proc.wait(60)
    except subprocess.TimeoutExpired:
        proc.kill()


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model-dir", required=True)
    p.add_argument("--threads", type=int, default=1, help="onnxruntime threads per replica (default 1)")
    p.add_argument("--replicas", type=int, default=2, help="replicas for the scale-out point (default 2)")
    p.add_argument("--duration", type=float, default=20.0, help="seconds per point (default 20)")
    p.add_argument("--port", type=int, default=8011, help="vadv2-serve's port (default 8011)")
    p.add_argument("--out", help="write the JSON report here")
    p.add_argument(
        "--ray-log", default="ray-serve.log", help="where `serve run` output goes (default ray-serve.log)"
    )
    args = p.parse_args()
    env = {**os.environ, "VADV2_LOG_LEVEL": "warning"}
    report: dict = {"threads": args.threads, "duration_s": args.duration}

    url = f"http://127.0.0.1:{args.port}"
    single = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "vadv2.service.cli",
            "--model-dir",
            args.model_dir,
            "--port",
            str(args.port),
            "--threads",
            str(args.threads),
        ],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        wait_ready(url, single, "/readyz")
        report["vadv2_serve_c1"] = measure(url, 1, args.duration)
    finally:
        stop(single)

    # Ray logs a lot: a pipe nobody reads would fill and block it.
    with open(args.ray_log, "w") as log:
        for replicas in (1, args.replicas):
            ray = subprocess.Popen(
                [
                    str(Path(sys.executable).with_name("serve")),
                    "run",
                    "vadv2.service.ray_serve:app_builder",
                    f"num_replicas={replicas}",
                    f"threads={args.threads}",
                    f"model_dir={Path(args.model_dir).resolve()}",
                ],
                env=env,
                stdout=log,
                stderr=subprocess.STDOUT,
            )
            try:
                wait_ready(RAY_URL, ray, "/readyz")
                report[f"ray_{replicas}_replicas_c1"] = measure(RAY_URL, 1, args.duration)
                if replicas > 1:
                    report[f"ray_{replicas}_replicas_c{replicas}"] = measure(RAY_URL, replicas, args.duration)
            finally:
                stop(ray)

    base, ray1 = report["vadv2_serve_c1"], report["ray_1_replicas_c1"]
    report["overhead_p50_ms"] = ray1["p50_ms"] - base["p50_ms"]
    report["overhead_p50_ratio"] = ray1["p50_ms"] / base["p50_ms"]
    for key, r in report.items():
        if isinstance(r, dict):
            print(
                f"{key:24s} {r['throughput_rps']:6.1f} req/s  p50 {r['p50_ms']:7.1f} ms  p99 {r['p99_ms']:7.1f} ms  "
                f"errors {r['errors']}  instances {len(r['instances'])}"
            )
    print(
        f"Ray Serve overhead at concurrency 1: {report['overhead_p50_ms']:+.1f} ms p50 "
        f"({report['overhead_p50_ratio']:.2f}x)"
    )
    if args.out:
        Path(args.out).write_text(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
