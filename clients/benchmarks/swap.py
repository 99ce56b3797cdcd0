"""Swap benchmark: does moving traffic between model versions drop or stall requests?

    python clients/benchmarks/swap.py --candidate runs/swap-candidates/vadv2/9 [--duration 60]

Builds a repository in a temporary folder with the shipped version (--model-dir) and serves it
with vadv2-serve --model-control-mode explicit and the default version policy (latest:1). A closed
loop of /plan requests (--concurrency, default 4, the load tester's binary bodies) runs first
for --baseline-s without swaps, then for --duration with a swap every --swap-every seconds: the
candidate folder (a vadv2-export of another version) is moved into the repository or out of it
and POST /v2/repository/models/<name>/load is called, so traffic moves to the candidate and back,
each time to a version verified, loaded and warmed beside the serving one, which then drains
and is unloaded. Prints the answers by status, p50/p99 without swaps, during the swap phase, and
of the requests that overlapped a swap, the load calls' durations, and the RSS of the server's
processes (server and decode workers) with one version and, at its peak, with two resident.
A benchmark, not a test: the figures depend on the machine, whose CPU is printed with them.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np
from serving import cpu_model, free_port, start, stop, wait_ready
from vadv2_client.loadtest import make_payloads

from vadv2.contract.arguments import integer_at_least, positive_number
from vadv2.contract.manifest import Manifest
from vadv2.service.settings import default_model_dir


def tree_rss_mb(pid: int) -> float:
    """RSS of `pid` and every process below it (the decode workers), MB."""
    parents: dict[int, int] = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / "stat").read_text()
                parents[int(entry.name)] = int(stat.rsplit(")", 1)[1].split()[1])
            except (OSError, ValueError, IndexError):
                continue
    tree, frontier = {pid}, [pid]
    while frontier:
        parent = frontier.pop()
        children = [p for p, pp in parents.items() if pp == parent and p not in tree]
        tree.update(children)
        frontier += children
    total = 0
    for p in tree:
        try:
            for line in Path(f"/proc/{p}/status").read_text().splitlines():
                if line.startswith("VmRSS:"):
                    total += int(line.split()[1])
        except OSError:
            continue
    return total / 1024


async def closed_loop(url: str, payloads: list, concurrency: int, duration: float) -> list[tuple]:
    """(start s, latency s, status, version) per request, back to back from `concurrency` clients."""
    results: list[tuple] = []
    t0 = time.perf_counter()
    async with httpx.AsyncClient(timeout=30, limits=httpx.Limits(max_connections=concurrency)) as http:

        async def client(k: int) -> None:
            i = k
            while time.perf_counter() - t0 < duration:
                call = payloads[i % len(payloads)]
                i += concurrency
                start_s = time.perf_counter()
                try:
                    r = await http.post(url + "/plan", content=call.content, headers=call.headers)
                    status = r.status_code
                    version = r.json()["model"]["version"] if status == 200 else None
                except httpx.HTTPError as exc:
                    status, version = type(exc).__name__, None
                results.append((start_s - t0, time.perf_counter() - start_s, status, version))

        await asyncio.gather(*(client(k) for k in range(concurrency)))
    return results


async def swapping(
    url: str, name: str, candidate: Path, stash: Path, slot: Path, every: float, duration: float
):
    """Moves the candidate into the repository or out of it and loads, every `every` seconds ->
    [(start s, end s, version now serving)] relative to this phase's start."""
    swaps = []
    t0 = time.perf_counter()
    async with httpx.AsyncClient(timeout=120) as http:
        while time.perf_counter() - t0 + every < duration:
            await asyncio.sleep(every)
            if slot.exists():
                slot.rename(stash)
            else:
                stash.rename(slot)
            begin = time.perf_counter() - t0
            r = await http.post(f"{url}/v2/repository/models/{name}/load", json={})
            r.raise_for_status()
            serving = (await http.get(url + "/model")).json()["version"]
            swaps.append((begin, time.perf_counter() - t0, serving))
    return swaps


def percentiles(latencies: list[float]) -> dict[str, float | None]:
    if not latencies:
        return {"p50_ms": None, "p99_ms": None, "max_ms": None}
    ms = np.array(latencies) * 1000
    return {
        "p50_ms": float(np.percentile(ms, 50)),
        "p99_ms": float(np.percentile(ms, 99)),
        "max_ms": float(ms.max()),
    }


async def measure(
    args, url: str, pid: int, payloads: list, name: str, candidate: Path, stash: Path, slot: Path
):
    rss: list[tuple[float, float]] = []
    stop_sampling = asyncio.Event()

    async def sample(t0: float) -> None:
        while not stop_sampling.is_set():
            rss.append((time.perf_counter() - t0, tree_rss_mb(pid)))
            await asyncio.sleep(0.2)

    baseline = await closed_loop(url, payloads, args.concurrency, args.baseline_s)
    one_version_mb = tree_rss_mb(pid)
    t0 = time.perf_counter()
    sampler = asyncio.create_task(sample(t0))
    loop, swaps = await asyncio.gather(
        closed_loop(url, payloads, args.concurrency, args.duration),
        swapping(url, name, candidate, stash, slot, args.swap_every, args.duration),
    )
    stop_sampling.set()
    await sampler
    return baseline, loop, swaps, rss, one_version_mb


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--model-dir", default=str(default_model_dir()), help="the serving version (default: the shipped one)"
    )
    p.add_argument(
        "--candidate", required=True, help="another version's export folder (<name>/<higher version>)"
    )
    p.add_argument(
        "--duration", type=positive_number, default=60.0, help="seconds of the swap phase (default 60)"
    )
    p.add_argument(
        "--baseline-s", type=positive_number, default=20.0, help="seconds without swaps first (default 20)"
    )
    p.add_argument(
        "--swap-every", type=positive_number, default=5.0, help="seconds between swaps (default 5)"
    )
    p.add_argument(
        "--concurrency", type=integer_at_least(1), default=4, help="closed-loop clients (default 4)"
    )
    p.add_argument("--out", default="runs/swap.json", help="JSON figures (default runs/swap.json)")
    args = p.parse_args()
    model_dir, candidate = Path(args.model_dir).resolve(), Path(args.candidate).resolve()
    served, cand = Manifest.load(model_dir, verify=False), Manifest.load(candidate, verify=False)
    if served.name != cand.name or int(cand.version) <= int(served.version):
        p.error(f"--candidate must be a higher version of {served.name} (got {cand.name} {cand.version})")
    out = Path(args.out).resolve()
    out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="vadv2-swap-") as tmp:
        repo = Path(tmp) / "repository"
        shutil.copytree(model_dir, repo / served.name / served.version)
        stash = Path(tmp) / "stash"
        shutil.copytree(candidate, stash)
        slot = repo / served.name / cand.version
        port = free_port()
        url = f"http://127.0.0.1:{port}"
        cmd = [
            sys.executable,
            "-m",
            "vadv2.service.cli",
            "--model-repository",
            str(repo),
            "--port",
            str(port),
        ]
        cmd += ["--model-control-mode", "explicit", "--allow-grpc", "false", "--log-level", "info"]
        proc = start(cmd, None, out.with_suffix(".log"))
        try:
            wait_ready(url, proc, "/readyz")
            payloads = make_payloads(httpx.get(url + "/model").json(), "binary", None)
            baseline, loop, swaps, rss, one_version_mb = asyncio.run(
                measure(args, url, proc.pid, payloads, served.name, candidate, stash, slot)
            )
        finally:
            stop(proc)
    statuses: dict[str, int] = {}
    for *_, status, _ in loop:
        statuses[str(status)] = statuses.get(str(status), 0) + 1
    overlapped = [
        lat for s, lat, status, _ in loop if any(s <= end and s + lat >= begin for begin, end, _ in swaps)
    ]
    during_swaps = [mb for t, mb in rss if any(begin <= t <= end for begin, end, _ in swaps)]
    report = {
        "cpu": cpu_model(),
        "cores": os.cpu_count(),
        "model_dir": str(model_dir),
        "candidate": str(candidate),
        "concurrency": args.concurrency,
        "duration_s": args.duration,
        "swap_every_s": args.swap_every,
        "baseline": {
            "requests": len(baseline),
            **percentiles([lat for _, lat, st, _ in baseline if st == 200]),
        },
        "swap_phase": {
            "requests": len(loop),
            "statuses": statuses,
            "not_200": len(loop) - statuses.get("200", 0),
            "versions": sorted({v for *_, v in loop if v is not None}),
            **percentiles([lat for _, lat, st, _ in loop if st == 200]),
        },
        "overlapping_a_swap": {"requests": len(overlapped), **percentiles(overlapped)},
        "swaps": [{"start_s": b, "load_call_s": e - b, "serving": v} for b, e, v in swaps],
        "rss_mb": {
            "one_version": one_version_mb,
            "peak_during_swaps": max(during_swaps, default=None),
            "peak": max((mb for _, mb in rss), default=None),
        },
    }
    out.write_text(json.dumps(report, indent=2))
    sp, ov, base = report["swap_phase"], report["overlapping_a_swap"], report["baseline"]
    calls = [s["load_call_s"] for s in report["swaps"]]
    print(f"CPU: {report['cpu']} ({report['cores']} cores)")
    print(
        f"baseline {args.baseline_s:.0f} s: {base['requests']} requests, p50 {base['p50_ms']:.0f} ms, p99 {base['p99_ms']:.0f} ms"
    )
    print(
        f"swap phase {args.duration:.0f} s, {len(calls)} swaps: {sp['requests']} requests, {sp['not_200']} not 200 "
        f"({sp['statuses']}), versions {sp['versions']}; p50 {sp['p50_ms']:.0f} ms, p99 {sp['p99_ms']:.0f} ms, "
        f"max {sp['max_ms']:.0f} ms"
    )
    if ov["requests"]:
        print(
            f"requests overlapping a swap: {ov['requests']}, p50 {ov['p50_ms']:.0f} ms, p99 {ov['p99_ms']:.0f} ms"
        )
    if calls:
        print(f"load calls: median {np.median(calls):.2f} s, max {max(calls):.2f} s")
    r = report["rss_mb"]
    print(
        f"RSS (server + decode workers): one version {r['one_version']:.0f} MB, peak during swaps {r['peak_during_swaps'] or float('nan'):.0f} MB"
    )
    return 0 if sp["not_200"] == 0 else 1


if __name__ == "__main__":
    raise SystemExit(main())
