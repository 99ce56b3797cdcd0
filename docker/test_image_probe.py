# ruff: noqa: T201  (a command-line check: printing its findings is its job)
"""HTTP checks for docker/test-image.sh, standard library only (runs on the host's python3).

python3 docker/test_image_probe.py ready URL TIMEOUT_S     wait for 200 on URL, print seconds
python3 docker/test_image_probe.py plan BASE_URL           one scene plan, one image (PNG) plan, one bad request
python3 docker/test_image_probe.py traffic BASE_URL SECONDS   mixed load for the metrics
python3 docker/test_image_probe.py queries DASHBOARD PROM_URL   every dashboard query, fail on no series
"""

from __future__ import annotations

import base64
import json
import random
import re
import struct
import sys
import threading
import time
import urllib.error
import urllib.parse
import urllib.request
import zlib


def call(method: str, url: str, body: dict | None = None, timeout: float = 30.0) -> tuple[int, dict]:
    data = None if body is None else json.dumps(body).encode()
    req = urllib.request.Request(url, data=data, method=method, headers={"Content-Type": "application/json"})
    try:
        with urllib.request.urlopen(req, timeout=timeout) as r:
            return r.status, json.loads(r.read() or b"null")
    except urllib.error.HTTPError as e:
        raw = e.read()
        try:
            return e.code, json.loads(raw)
        except ValueError:
            return e.code, {"raw": raw.decode(errors="replace")[:200]}


def ready(url: str, timeout: float) -> None:
    start = time.monotonic()
    while time.monotonic() - start < timeout:
        try:
            with urllib.request.urlopen(url, timeout=2) as r:
                if r.status == 200:
                    print(f"{time.monotonic() - start:.1f}")
                    return
        except (urllib.error.URLError, ConnectionError, TimeoutError, OSError):
            pass
        time.sleep(0.2)
    sys.exit(f"not ready after {timeout:.0f} s: {url}")


def png(pixels: bytes, width: int, height: int) -> bytes:
    """An 8-bit greyscale PNG (filter 0 per row)."""
    rows = b"".join(b"\0" + pixels[y * width : (y + 1) * width] for y in range(height))

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", ihdr)
        + chunk(b"IDAT", zlib.compress(rows))
        + chunk(b"IEND", b"")
    )


class Requests:
    def __init__(self, base: str):
        self.base = base
        code, self.model = call("GET", f"{base}/model")
        if code != 200:
            sys.exit(f"GET /model -> {code} {self.model}")
        self.rng = random.Random(0)

    def common(self) -> dict:
        return {
            "navi": self.model["navi_classes"][0],
            "ego_state": {f: 0.0 for f in self.model["ego_state_fields"]},
        }

    def scene(self, **extra) -> dict:
        """Encoded scene: per group (M, D) float32 tokens as little-endian base64."""
        scene = {}
        for g in self.model["scene_groups"]:
            n = g["default_size"] * g["d_model"]
            raw = struct.pack(f"<{n}f", *(self.rng.gauss(0, 1) for _ in range(n)))
            scene[g["name"]] = {
                "tokens": {
                    "b64": base64.b64encode(raw).decode(),
                    "shape": [g["default_size"], g["d_model"]],
                    "dtype": "float32",
                }
            }
        return {**self.common(), "scene": scene, **extra}

    def images(self, **extra) -> dict:
        history, h, w = self.model["image_shape"]
        frames = []
        for _ in range(history):
            pixels = bytes(self.rng.randrange(256) if self.rng.random() < 0.05 else 0 for _ in range(h * w))
            frames.append(base64.b64encode(png(pixels, w, h)).decode())
        return {**self.common(), "images": frames, **extra}


def plan(base: str) -> None:
    r = Requests(base)
    print(
        f"model {r.model['name']}/{r.model['version']} checksum {r.model['checksum'][:12]}, "
        f"groups {[(g['name'], g['default_size'], g['d_model']) for g in r.model['scene_groups']]}, "
        f"images {r.model['image_shape']}"
    )
    for kind, body in (("scene", r.scene()), ("images (PNG)", r.images())):
        code, resp = call("POST", f"{base}/plan", body)
        if code != 200 or not resp.get("trajectories"):
            sys.exit(f"/plan {kind} -> {code} {json.dumps(resp)[:300]}")
        t = resp["timings"]
        print(
            f"/plan {kind}: 200, {len(resp['trajectories'])} trajectories, top1 {resp['confidence']['top1']:.3f}, "
            f"decision {resp['decision']['use']}, encoder {t['encoder_ms']:.1f} ms, planner {t['planner_ms']:.1f} ms, "
            f"total {t['total_ms']:.1f} ms"
        )
    code, resp = call("POST", f"{base}/plan", {"navi": "nowhere"})
    err = resp.get("error", {}) if isinstance(resp, dict) else {}
    if not (400 <= code < 500 and err.get("code") == code and err.get("type") and err.get("message")):
        sys.exit(f"bad request -> {code} {json.dumps(resp)[:300]} (expected a 4xx error envelope)")
    print(f"bad /plan: {code} {err['type']}: {err['message'][:80]}")


def traffic(base: str, seconds: float) -> None:
    """Scene and image plans from 4 threads, some forced to the fallback planner (threshold 1; the
    container runs with VADV2_THRESHOLD_MAX=1), some with a deadline nobody can meet (rejections)
    and some invalid (4xx), so every dashboard panel has data."""
    r = Requests(base)
    bodies = [
        r.scene(),
        r.images(),
        r.scene(confidence_threshold=1.0),
        r.scene(deadline_ms=0.001),
        {"navi": 1},
    ]
    counts: dict[int, int] = {}
    lock = threading.Lock()
    end = time.monotonic() + seconds

    def worker(i: int) -> None:
        k = i
        while time.monotonic() < end:
            code, _ = call("POST", f"{base}/plan", bodies[k % len(bodies)])
            with lock:
                counts[code] = counts.get(code, 0) + 1
            k += 1

    threads = [threading.Thread(target=worker, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    print(f"traffic {seconds:.0f} s: " + ", ".join(f"{n} x {c}" for c, n in sorted(counts.items())))
    if not counts.get(200):
        sys.exit("no request succeeded")


def queries(dashboard: str, prom: str) -> None:
    with open(dashboard) as f:
        board = json.load(f)
    # Grafana fills the variables in; here each takes its "All" value.
    values_of = {v["name"]: v.get("allValue", ".*") for v in board.get("templating", {}).get("list", [])}
    panels = board["panels"]
    exprs = [(p["title"], t["expr"]) for p in panels for t in p.get("targets", [])]
    empty = []
    for title, expr in exprs:
        expr = re.sub(r"\$(\w+)", lambda m: values_of.get(m.group(1), m.group(0)), expr)
        url = f"{prom}/api/v1/query?" + urllib.parse.urlencode({"query": expr})
        with urllib.request.urlopen(url, timeout=10) as resp:
            out = json.load(resp)
        result = out["data"]["result"] if out.get("status") == "success" else []
        values = ", ".join(
            (",".join(f"{k}={v}" for k, v in s["metric"].items() if k not in ("instance", "job")) or "-")
            + f" {float(s['value'][1]):.4g}"
            for s in result
        )
        print(f"  {len(result)} series  {title}: {expr}\n      {values}")
        # The image runs no shadow version: its panels have nothing to show.
        if not result and "vadv2_shadow_" not in expr:
            empty.append(expr)
    print(f"{len(exprs) - len(empty)} of {len(exprs)} dashboard queries returned series")
    if empty:
        sys.exit(f"no series for: {empty}")


if __name__ == "__main__":
    cmd, *args = sys.argv[1:]
    if cmd == "ready":
        ready(args[0], float(args[1]))
    elif cmd == "plan":
        plan(args[0])
    elif cmd == "traffic":
        traffic(args[0], float(args[1]))
    elif cmd == "queries":
        queries(args[0], args[1])
    else:
        sys.exit(__doc__)
