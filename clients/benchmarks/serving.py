"""Serving benchmark: the default model served four ways and loaded identically.

    python clients/benchmarks/serving.py --model-dir service/model_repository/vadv2/5 \
        --checkpoint models/default/vadv2.pt [--planner-variant int8_rerank] --out runs/serving.json

(1) vadv2-serve, with the binary (safetensors) encoded-scene body and with the JSON base64 body,
(2) LitServe serving the same planner graph through onnxruntime (JSON base64 body, one worker):
a generic peer on the same graph, (3) a plain FastAPI endpoint running the PyTorch checkpoint
eagerly per request (the naive baseline a user would write), (4) the bare onnxruntime planner
session called in-process on the same inputs (the limit). Every engine runs the same planner
variant (--planner-variant, fp32 by default). Each server gets a closed loop at concurrency 1
(the serving overhead: throughput and p50 against the bare session's), a closed loop at
--concurrency (saturation), and open loops at 50 % and 80 % of (1)'s saturation rate. Ratios are
to (4). Needs the train/export extras (torch) for (3) and the `benchmark` extra (litserve) for
(2); a benchmark, not a test.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import httpx
import numpy as np
from vadv2_client.loadtest import make_payloads, run_closed, run_open, summarize

from vadv2.contract.manifest import Manifest
from vadv2.contract.sessions import ort_session

NAIVE_APP = textwrap.dedent("""
    import os, torch, numpy as np
    from fastapi import FastAPI, Request
    from vadv2.models.checkpoint import load_checkpoint
    from vadv2.models.scene_tokens import SceneTokens
    torch.set_num_threads(int(os.environ["THREADS"]))
    model, _ = load_checkpoint(os.environ["CHECKPOINT"])
    app = FastAPI()

    @app.get("/model")
    def info():
        c = model.config
        return {"scene_groups": [{"name": g.name, "default_size": g.size, "d_model": c.d_model} for g in c.active_groups],
                "ego_state_fields": list(c.ego_state_fields), "image_shape": [c.image_history, c.image_height, c.image_width]}

    @app.get("/metrics")
    def metrics():
        return ""

    @app.post("/plan")
    async def plan(request: Request):
        import json, base64
        body = json.loads(await request.body())
        dec = lambda t: torch.from_numpy(np.frombuffer(base64.b64decode(t["b64"]), "<f4").reshape(t["shape"]).copy())
        tokens = {g: dec(v["tokens"])[None] for g, v in body["scene"].items()}
        scene = SceneTokens(tokens, {g: torch.ones(t.shape[:2], dtype=torch.bool) for g, t in tokens.items()})
        navi = torch.zeros(1, len(model.config.navi_classes)); navi[0, 0] = 1
        ego = torch.tensor([list(body["ego_state"].values())], dtype=torch.float32)
        with torch.no_grad():
            probs = model.planner(scene, navi, ego).logits.softmax(-1)[0]
        p, i = probs.topk(body.get("top_k", 5))
        return {"indices": i.tolist(), "probabilities": p.tolist(), "trajectories": model.vocabulary[i].tolist()}
""")

# The same planner.onnx behind LitServe, decoding the JSON body as the naive app does.
LITSERVE_APP = textwrap.dedent("""
    import base64, os, sys
    from pathlib import Path
    import litserve as ls, numpy as np
    from vadv2.contract.manifest import Manifest
    from vadv2.contract.sessions import ort_session

    class Planner(ls.LitAPI):
        def setup(self, device):
            model_dir = Path(os.environ["MODEL_DIR"])
            manifest = Manifest.load(model_dir)
            self.config = manifest.config
            self.sess = ort_session(model_dir / manifest.path_of(os.environ["PLANNER_KEY"]), int(os.environ["THREADS"]))
            self.vocabulary = np.load(model_dir / manifest.files["vocabulary"].path)

        def decode_request(self, request):  # LitServe passes the parsed JSON body as `request`
            body, c = request, self.config
            dec = lambda t: np.frombuffer(base64.b64decode(t["b64"]), "<f4").reshape(t["shape"])
            feeds = {}
            for g, v in body["scene"].items():
                feeds[f"{g}_tokens"] = dec(v["tokens"])[None]
                feeds[f"{g}_mask"] = np.ones(feeds[f"{g}_tokens"].shape[:2], bool)
            navi = np.zeros((1, len(c.navi_classes)), np.float32); navi[0, 0] = 1
            feeds.update(navi=navi, ego_state=np.array([list(body["ego_state"].values())], np.float32),
                         candidates=np.zeros((1, 0, c.num_waypoints, 2), np.float32))
            return feeds, body.get("top_k", 5)

        def predict(self, x):
            feeds, k = x
            probs = self.sess.run(["probabilities"], feeds)[0][0]
            top = np.argsort(-probs)[:k]
            return top, probs[top]

        def encode_response(self, output):
            top, p = output
            return {"indices": top.tolist(), "probabilities": p.tolist(), "trajectories": self.vocabulary[top].tolist()}

    if __name__ == "__main__":
        server = ls.LitServer(Planner(api_path="/plan"), accelerator="cpu", workers_per_device=1)
        server.run(port=int(sys.argv[1]), log_level="warning", generate_client_file=False)
""")


def wait_ready(url: str, proc: subprocess.Popen, path: str) -> None:
    end = time.monotonic() + 120
    while time.monotonic() < end:
        if proc.poll() is not None:
            raise RuntimeError(
                f"{url}: the server exited with code {proc.returncode} (see its .log beside --out)"
            )
        try:
            if httpx.get(url + path, timeout=1).status_code == 200:
                return
        except httpx.HTTPError:
            time.sleep(0.2)
    raise RuntimeError(f"{url} never became ready")


def load_server(
    url: str, payloads: list, duration: float, rates: list[float] | None, concurrency: int
) -> dict:
    one = summarize(*asyncio.run(run_closed(url, payloads, 1, duration, 10**6, 30.0)), None)
    sat = summarize(*asyncio.run(run_closed(url, payloads, concurrency, duration, 10**6, 30.0)), None)
    out = {
        "c1_rps": one["throughput_rps"],
        "c1": one,
        "saturation_rps": sat["throughput_rps"],
        "saturation": sat,
    }
    for r in rates or [0.5 * sat["throughput_rps"], 0.8 * sat["throughput_rps"]]:
        out[f"open_{r:.1f}"] = summarize(*asyncio.run(run_open(url, payloads, r, duration, 10**6, 30.0)), r)
    return out


def bare(model_dir: Path, key: str, threads: int, duration: float, rates: list[float]) -> dict:
    """The planner session in-process, one request at a time, on the service's inputs."""

    manifest = Manifest.load(model_dir)
    c = manifest.config
    sess = ort_session(model_dir / manifest.path_of(key), threads)
    rng = np.random.default_rng(0)
    feeds = {
        "navi": np.eye(len(c.navi_classes), dtype=np.float32)[:1],
        "ego_state": np.array([[22.0] + [0.0] * (len(c.ego_state_fields) - 1)], np.float32),
        "candidates": np.zeros((1, 0, c.num_waypoints, 2), np.float32),
    }
    for g in c.active_groups:
        feeds[f"{g.name}_tokens"] = rng.normal(size=(1, g.size, c.d_model)).astype(np.float32)
        feeds[f"{g.name}_mask"] = np.ones((1, g.size), bool)
    for _ in range(5):
        sess.run(None, feeds)
    times, t0 = [], time.perf_counter()
    while time.perf_counter() - t0 < duration:
        t = time.perf_counter()
        sess.run(None, feeds)
        times.append(time.perf_counter() - t)
    rps = len(times) / (time.perf_counter() - t0)
    c1 = {"p50_ms": float(np.percentile(times, 50) * 1000), "p99_ms": float(np.percentile(times, 99) * 1000)}
    out = {"c1_rps": rps, "c1": c1, "saturation_rps": rps}  # one request at a time is its saturation
    for rate in rates:  # open loop, one server thread: latency from each scheduled arrival
        n, start, lat = int(rate * duration), time.perf_counter(), []
        for i in range(n):
            scheduled = start + i / rate
            now = time.perf_counter()
            if now < scheduled:
                time.sleep(scheduled - now)
            sess.run(None, feeds)
            lat.append(time.perf_counter() - scheduled)
        arr = np.array(lat) * 1000
        out[f"open_{rate:.1f}"] = {
            "p50_ms": float(np.percentile(arr, 50)),
            "p99_ms": float(np.percentile(arr, 99)),
            "requests": n,
        }
    return out


def start(cmd: list[str], env: dict, log: Path) -> subprocess.Popen:
    """A server process in a session of its own, its output to `log` (an unread pipe would fill
    and stall it)."""
    with log.open("w") as out:
        return subprocess.Popen(
            cmd, env=env, stdout=out, stderr=subprocess.STDOUT, text=True, start_new_session=True
        )


def stop(proc: subprocess.Popen) -> None:
    """SIGTERM to the server's whole process group: LitServe's workers outlive their parent."""
    with contextlib.suppress(ProcessLookupError):
        os.killpg(proc.pid, signal.SIGTERM)
    proc.wait()


def serve(cmd: list[str], env: dict, url: str, ready: str, payloads: list, args, rates, log: Path) -> dict:
    """Starts one server, loads it (closed loop, then the open loops at `rates`), stops it."""
    proc = start(cmd, env, log)
    try:
        wait_ready(url, proc, ready)
        return load_server(url, payloads, args.duration, rates, args.concurrency)
    finally:
        stop(proc)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model-dir", required=True)
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--duration", type=float, default=15.0)
    p.add_argument("--concurrency", type=int, default=8)
    p.add_argument("--out", default="runs/serving.json", help="JSON figures (default runs/serving.json)")
    p.add_argument("--no-litserve", action="store_true", help="skip the LitServe peer")
    p.add_argument(
        "--planner-variant",
        default="fp32",
        choices=["fp32", "int8", "int8_rerank"],
        help="the planner graph every onnxruntime engine runs (default fp32)",
    )
    args = p.parse_args()
    key = "planner" if args.planner_variant == "fp32" else f"planner_{args.planner_variant}"
    if key not in Manifest.load(Path(args.model_dir)).files:
        p.error(f"{args.model_dir} has no {args.planner_variant} planner (its manifest lists none)")
    env = {
        **os.environ,
        "OMP_NUM_THREADS": str(args.threads),
        "THREADS": str(args.threads),
        "PLANNER_KEY": key,
    }
    env.update(CHECKPOINT=args.checkpoint, MODEL_DIR=args.model_dir)
    port = 8123
    url = f"http://127.0.0.1:{port}"
    ours = [sys.executable, "-m", "vadv2.service.cli", "--model-dir", args.model_dir, "--port", str(port)]
    ours += ["--threads", str(args.threads), "--log-level", "warning", "--max-queue-size", "1000"]
    ours += ["--planner-variant", args.planner_variant]  # the graph the peers and the bare session run
    results = {}
    folder = Path(args.out).resolve().parent
    folder.mkdir(parents=True, exist_ok=True)
    proc = start(ours, env, folder / "vadv2-serve.log")
    try:
        wait_ready(url, proc, "/readyz")
        info = httpx.get(url + "/model").json()
        results["vadv2-serve (safetensors)"] = load_server(
            url, make_payloads(info, "binary", None), args.duration, None, args.concurrency
        )
        sat = results["vadv2-serve (safetensors)"]["saturation_rps"]
        rates = [0.5 * sat, 0.8 * sat]
        json_payloads = make_payloads(info, "json", None)
        results["vadv2-serve (JSON base64)"] = load_server(
            url, json_payloads, args.duration, rates, args.concurrency
        )
    finally:
        stop(proc)
    peers = [("naive FastAPI + PyTorch eager", "vadv2_naive_torch_app.py", NAIVE_APP)]
    if not args.no_litserve:
        peers.insert(0, ("LitServe, same planner.onnx", "vadv2_litserve_app.py", LITSERVE_APP))
    for i, (name, file, source) in enumerate(peers, 1):
        app, peer_port = folder / file, str(port + i)
        app.write_text(source)
        if source is NAIVE_APP:
            cmd = [sys.executable, "-m", "uvicorn", "--app-dir", str(folder), f"{app.stem}:app"]
            cmd, ready = [*cmd, "--port", peer_port, "--log-level", "warning"], "/model"
        else:
            cmd, ready = [sys.executable, str(app), peer_port], "/health"
        try:
            peer_url, log = f"http://127.0.0.1:{peer_port}", folder / f"{app.stem}.log"
            results[name] = serve(cmd, env, peer_url, ready, json_payloads, args, rates, log)
        finally:
            app.unlink(missing_ok=True)
    results["bare onnxruntime in-process"] = bare(
        Path(args.model_dir), key, args.threads, args.duration, rates
    )
    limit = results["bare onnxruntime in-process"]
    print(f"planner variant: {args.planner_variant}")
    print(
        f"{'server':<32} {'c=1 req/s':>9} {'x bare':>7} {'c=1 p50':>8} {'- bare':>7} {'sat. req/s':>10} {'x bare':>7}   "
        + "   ".join(f"p50/p99 @{r:.1f} rps (x bare)" for r in rates)
    )
    for name, r in results.items():
        cells = []
        for rate in rates:
            cell = r.get(f"open_{rate:.1f}", {})
            b = limit[f"open_{rate:.1f}"]
            cells.append(
                f"{cell.get('p50_ms', float('nan')):7.1f}/{cell.get('p99_ms', float('nan')):7.1f} ms "
                f"({cell.get('p50_ms', float('nan')) / b['p50_ms']:.2f}/{cell.get('p99_ms', float('nan')) / b['p99_ms']:.2f})"
            )
        p50 = r["c1"]["p50_ms"]
        print(
            f"{name:<32} {r['c1_rps']:>9.1f} {r['c1_rps'] / limit['c1_rps']:>7.2f} {p50:>6.1f}ms "
            f"{p50 - limit['c1']['p50_ms']:>+5.1f}ms {r['saturation_rps']:>10.1f} "
            f"{r['saturation_rps'] / limit['saturation_rps']:>7.2f}   " + "   ".join(cells)
        )
    figures = {"planner_variant": args.planner_variant, "rates": rates, "results": results}
    Path(args.out).write_text(json.dumps(figures, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
