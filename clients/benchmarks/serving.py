"""Serving benchmark: the default model served four ways and loaded identically.

    python clients/benchmarks/serving.py --model-dir service/model_repository/vadv2/9 \
        --checkpoint models/default/vadv2.pt [--planner-variant int8_rerank] --out runs/serving.json

(1) vadv2-serve, with the binary (safetensors) encoded-scene body and with the JSON base64 body,
(2) LitServe serving the same planner graph through onnxruntime (JSON base64 body, one worker):
a generic peer on the same graph, (3) a plain FastAPI endpoint running the PyTorch checkpoint
eagerly per request (the naive baseline a user would write), (4) the bare onnxruntime planner
session called in-process on the same inputs (the limit). Every engine runs the same planner
variant (--planner-variant, fp32 by default). Each engine gets a closed loop at concurrency 1
(the serving overhead: throughput and p50 against the bare session's), a closed loop at
--concurrency (saturation), and open loops at 50 % and 80 % of (1)'s saturation rate. All servers
stay up and every load is split into --turns short turns taken in rotation, so the engines share
the machine's slow and fast spells (run one after another, the bare session moved 16.6 to 21.6
plans/s between runs here). Ratios are to (4). The closed loops go through httpx (as the SDK) or,
with --client raw, bare HTTP/1.1 keep-alive connections (the client library's cost left out); the
open loops always through httpx. Needs the train/export extras (torch) for (3) and
the `benchmark` extra (litserve) for (2); a benchmark, not a test. Here the load generator shares
the server's cores; overhead.py measures the serving overhead with a core each.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import importlib.util
import json
import os
import signal
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import httpx
import numpy as np
from vadv2_client.loadtest import make_payloads, run_closed, run_closed_raw, run_open, summarize

from vadv2.contract.arguments import integer_at_least, positive_number
from vadv2.contract.manifest import Manifest, planner_key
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
    from vadv2.contract.manifest import Manifest, planner_key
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


BARE = "bare onnxruntime in-process"


def cpu_model() -> str:
    """The CPU a figure came from: lscpu's model name, family and model (AMD's "EPYC" alone does not
    tell Zen 3 from Zen 4), and the vector extensions int8 speed depends on."""
    fields: dict[str, str] = {}
    with contextlib.suppress(OSError, subprocess.CalledProcessError):
        out = subprocess.run(
            ["lscpu"], capture_output=True, text=True, check=True, env={**os.environ, "LC_ALL": "C"}
        ).stdout
        fields = dict(line.split(":", 1) for line in out.splitlines() if ":" in line)
    fields = {k.strip(): v.strip() for k, v in fields.items()}
    flags = set(fields.get("Flags", "").split())
    isa = [f for f in ("avx2", "avx512f", "avx512_vnni", "amx_int8") if f in flags]
    name = fields.get("Model name", "unknown CPU")
    return f"{name} (family {fields.get('CPU family', '?')} model {fields.get('Model', '?')}; {' '.join(isa) or 'no AVX2'})"


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def check_free(port: int) -> None:
    """A server left over on a port would answer for the one this run starts (which then fails
    to bind): refuse to measure it."""
    with socket.socket() as sock:
        if sock.connect_ex(("127.0.0.1", port)) == 0:
            raise SystemExit(f"serving.py: port {port} is already in use; stop what listens there first")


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


class Bare:
    """The planner session in-process, one request at a time, on the service's inputs: the limit."""

    def __init__(self, model_dir: Path, key: str, threads: int, feeds: dict[str, np.ndarray] | None = None):
        """`feeds`: the planner graph's inputs (batch 1); by default a random scene of the served shapes."""
        manifest = Manifest.load(model_dir)
        c = manifest.config
        self.sess = ort_session(model_dir / manifest.path_of(key), threads)
        if feeds is None:
            rng = np.random.default_rng(0)
            feeds = {
                "navi": np.eye(len(c.navi_classes), dtype=np.float32)[:1],
                "ego_state": np.array([[22.0] + [0.0] * (len(c.ego_state_fields) - 1)], np.float32),
                "candidates": np.zeros((1, 0, c.num_waypoints, 2), np.float32),
            }
            for g in c.active_groups:
                feeds[f"{g.name}_tokens"] = rng.normal(size=(1, g.size, c.d_model)).astype(np.float32)
                feeds[f"{g.name}_mask"] = np.ones((1, g.size), bool)
        self.feeds = feeds
        for _ in range(5):
            self.sess.run(None, self.feeds)

    def closed(self, duration: float) -> tuple[list, float]:
        """Back to back: at any concurrency, one request at a time is what one session does."""
        results, t0 = [], time.perf_counter()
        while time.perf_counter() - t0 < duration:
            t = time.perf_counter()
            self.sess.run(None, self.feeds)
            results.append((time.perf_counter() - t, "ok", None))
        return results, time.perf_counter() - t0

    def open(self, rate: float, duration: float) -> tuple[list, float]:
        """Arrivals at `rate`, served in order: latency from each scheduled arrival."""
        results, t0 = [], time.perf_counter()
        for i in range(int(rate * duration)):
            scheduled = t0 + i / rate
            now = time.perf_counter()
            if now < scheduled:
                time.sleep(scheduled - now)
            self.sess.run(None, self.feeds)
            results.append((time.perf_counter() - scheduled, "ok", None))
        return results, time.perf_counter() - t0


def in_turns(loads: dict, seconds: float, turns: int, offered: float | None) -> dict[str, dict]:
    """Runs each load (name -> fn(duration) -> (results, wall)) for seconds / turns, in rotation,
    `turns` times, and summarises each over all its turns: a slow spell of the shared machine
    falls on every engine alike instead of on whichever ran then."""
    results: dict[str, list] = {name: [] for name in loads}
    walls = dict.fromkeys(loads, 0.0)
    for _ in range(turns):
        for name, fn in loads.items():
            got, wall = fn(seconds / turns)
            results[name] += got
            walls[name] += wall
    return {name: summarize(results[name], walls[name], offered) for name in loads}


def start(cmd: list[str], env: dict, log: Path, cores: set[int] | None = None) -> subprocess.Popen:
    """A server process in a session of its own, its output to `log` (an unread pipe would fill
    and stall it); with `cores`, it and every thread and process it starts run on those only."""
    pin = None if cores is None else (lambda: os.sched_setaffinity(0, cores))
    with log.open("w") as out:
        return subprocess.Popen(
            cmd,
            env=env,
            stdout=out,
            stderr=subprocess.STDOUT,
            text=True,
            start_new_session=True,
            preexec_fn=pin,
        )


def stop(proc: subprocess.Popen) -> None:
    """SIGTERM to the server's whole process group: LitServe's workers outlive their parent."""
    with contextlib.suppress(ProcessLookupError):
        os.killpg(proc.pid, signal.SIGTERM)
    proc.wait()


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model-dir", required=True)
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--threads", type=integer_at_least(1), default=2)
    p.add_argument(
        "--duration",
        type=positive_number,
        default=12.0,
        help="seconds per engine and load, over all turns (default 12)",
    )
    p.add_argument(
        "--turns", type=integer_at_least(1), default=4, help="turns the load is split into (default 4)"
    )
    p.add_argument("--concurrency", type=integer_at_least(1), default=8)
    p.add_argument("--out", default="runs/serving.json", help="JSON figures (default runs/serving.json)")
    p.add_argument("--no-litserve", action="store_true", help="skip the LitServe peer")
    p.add_argument(
        "--planner-variant",
        default="fp32",
        choices=["fp32", "int8", "int8_rerank"],
        help="the planner graph every onnxruntime engine runs (default fp32)",
    )
    p.add_argument(
        "--client",
        default="httpx",
        choices=["httpx", "raw"],
        help="closed-loop client for every server: httpx (as the SDK) or bare HTTP/1.1 over asyncio "
        "streams, which leaves the client library's own cost out (default httpx)",
    )
    args = p.parse_args()
    if not args.no_litserve and importlib.util.find_spec("litserve") is None:
        # Checked now: the peer would otherwise fail in its own process, seen only as an exit code.
        p.error('the LitServe peer needs litserve: pip install -e ".[benchmark]", or pass --no-litserve')
    key = planner_key(args.planner_variant)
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
    ours += ["--grpc-port", str(free_port())]
    ours += ["--threads", str(args.threads), "--log-level", "warning", "--max-queue-size", "1000"]
    ours += ["--planner-variant", args.planner_variant]  # the graph the peers and the bare session run
    folder = Path(args.out).resolve().parent
    folder.mkdir(parents=True, exist_ok=True)
    servers = {"vadv2-serve": ([*ours], "/readyz", url)}
    peers = [("naive FastAPI + PyTorch eager", "vadv2_naive_torch_app.py", NAIVE_APP)]
    if not args.no_litserve:
        peers.insert(0, ("LitServe, same planner graph", "vadv2_litserve_app.py", LITSERVE_APP))
    apps = []
    for i, (name, file, source) in enumerate(peers, 1):
        app, peer_port = folder / file, str(port + i)
        app.write_text(source)
        apps.append(app)
        if source is NAIVE_APP:
            cmd = [sys.executable, "-m", "uvicorn", "--app-dir", str(folder), f"{app.stem}:app"]
            servers[name] = (
                [*cmd, "--port", peer_port, "--log-level", "warning"],
                "/model",
                f"http://127.0.0.1:{peer_port}",
            )
        else:
            servers[name] = (
                [sys.executable, str(app), peer_port],
                "/health",
                f"http://127.0.0.1:{peer_port}",
            )
    # All servers stay up (idle ones cost nothing) and are loaded in turns with the bare session.
    for i in range(len(servers)):
        check_free(port + i)
    procs = {}
    try:
        for name, (cmd, _, _) in servers.items():
            procs[name] = start(cmd, env, folder / f"{name.split()[0].strip(',').lower()}.log")
        for name, (_, ready, server_url) in servers.items():
            wait_ready(server_url, procs[name], ready)
        info = httpx.get(url + "/model").json()
        binary, json_body = make_payloads(info, "binary", None), make_payloads(info, "json", None)
        targets = {
            "vadv2-serve (safetensors)": (url, binary),
            "vadv2-serve (JSON base64)": (url, json_body),
        }
        targets.update({name: (servers[name][2], json_body) for name, *_ in peers})
        engine = Bare(Path(args.model_dir), key, args.threads)

        closed_loop = run_closed_raw if args.client == "raw" else run_closed

        def closed(concurrency: int) -> dict:
            loads = {
                name: (lambda d, u=u, pl=pl: asyncio.run(closed_loop(u, pl, concurrency, d, 10**6, 30.0)))
                for name, (u, pl) in targets.items()
            }
            loads[BARE] = engine.closed
            return in_turns(loads, args.duration, args.turns, None)

        one, sat = closed(1), closed(args.concurrency)
        ours_sat = sat["vadv2-serve (safetensors)"]["throughput_rps"]
        rates = [0.5 * ours_sat, 0.8 * ours_sat]
        opened = {}
        for rate in rates:
            loads = {
                name: (lambda d, u=u, pl=pl, r=rate: asyncio.run(run_open(u, pl, r, d, 10**6, 30.0)))
                for name, (u, pl) in targets.items()
            }
            loads[BARE] = lambda d, r=rate: engine.open(r, d)
            opened[rate] = in_turns(loads, args.duration, args.turns, rate)
    finally:
        for proc in procs.values():
            stop(proc)
        for app in apps:
            app.unlink(missing_ok=True)
    results = {
        name: {
            "c1_rps": one[name]["throughput_rps"],
            "c1": one[name],
            "saturation_rps": sat[name]["throughput_rps"],
            "saturation": sat[name],
            **{f"open_{r:.1f}": opened[r][name] for r in rates},
        }
        for name in one
    }
    limit = results[BARE]
    print(
        f"planner variant: {args.planner_variant}; closed loops through {args.client}; {args.turns} turns of {args.duration / args.turns:.1f} s per engine and load"
    )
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
    figures = {
        "planner_variant": args.planner_variant,
        "client": args.client,
        "rates": rates,
        "results": results,
    }
    Path(args.out).write_text(json.dumps(figures, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
