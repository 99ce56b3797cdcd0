"""Hostile input and hostile clients against a real vadv2-serve process: every bad body
answers 4xx in the envelope naming the field, the limits hold while reading, the event loop keeps
answering while large bodies decode, departed clients are not errors, SIGTERM exits 0."""

import contextlib
import hashlib
import json
import os
import re
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
import zlib
from pathlib import Path

import httpx
import numpy as np
import pytest

from tests.conftest import LiveServer

V2 = "/v2/models/vadv2/infer"


@pytest.fixture(scope="module")
def server(tiny_model_dir):
    srv = LiveServer(tiny_model_dir, header_timeout_s=1, body_timeout_s=3, max_batch_size=1)
    yield srv
    srv.stop()


@pytest.fixture(scope="module")
def info(server):
    return httpx.get(server.url + "/model").json()


def rss_mb(pid: int) -> float:
    with open(f"/proc/{pid}/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith("VmRSS")) / 1024


def safetensors_body(header: dict, data: bytes = b"") -> bytes:
    head = json.dumps(header).encode()
    return struct.pack("<Q", len(head)) + head + data


def png_header_only(width: int, height: int) -> bytes:
    """A PNG that claims width x height pixels: 40-odd bytes, no image data needed to open it."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", ihdr)
        + chunk(b"IDAT", zlib.compress(b"\0" * 16))
        + chunk(b"IEND", b"")
    )


def scene(info, **override):
    d = info["scene_groups"][0]["d_model"]
    groups = {g["name"]: {"tokens": [[0.1] * d] * g["default_size"]} for g in info["scene_groups"]}
    return {"scene": {**groups, **override}, "navi": 0, "ego_state": [20, 0, 0, 0, 0]}


def v2_body(info, **override):
    d = info["scene_groups"][0]["d_model"]
    inputs = {}
    for g in info["scene_groups"]:
        n = g["default_size"]
        inputs[f"{g['name']}_tokens"] = {"shape": [1, n, d], "datatype": "FP32", "data": [0.1] * (n * d)}
        inputs[f"{g['name']}_mask"] = {"shape": [1, n], "datatype": "BOOL", "data": [True] * n}
    inputs["navi"] = {"shape": [1, 6], "datatype": "FP32", "data": [1, 0, 0, 0, 0, 0]}
    inputs["ego_state"] = {"shape": [1, 5], "datatype": "FP32", "data": [20, 0, 0, 0, 0]}
    inputs.update(override)
    return {"inputs": [{"name": k, **v} for k, v in inputs.items()]}


JSON = {"content-type": "application/json"}
ST = {"content-type": "application/x-safetensors"}
DEEP = b"[" * 10_000 + b"]" * 10_000


def catalogue(info):
    """(class, path, body bytes, headers, field the error must name or None)."""
    d = info["scene_groups"][0]["d_model"]
    frames = info["image_shape"][0]
    b64 = __import__("base64").b64encode
    st_ok = {"navi": {"dtype": "F32", "shape": [6], "data_offsets": [0, 24]}}
    return [
        # 1. unbounded parsing
        ("deep json", "/plan", DEEP, JSON, None),
        ("deep json", V2, DEEP, JSON, None),
        ("deep safetensors header", "/plan", struct.pack("<Q", len(DEEP)) + DEEP, ST, "body"),
        ("deep field", "/plan", json.dumps(scene(info)).replace('"navi": 0', '"navi": ' + "[" * 5000 + "]" * 5000).encode(), JSON, None),
        # 2. shape arithmetic
        ("shape overflow b64", "/plan", json.dumps(scene(info, map={"tokens": {"b64": "", "shape": [4294967296, 4294967296], "dtype": "float32"}})).encode(), JSON, "scene.map.tokens"),
        ("shape overflow safetensors", "/plan", safetensors_body({"map_tokens": {"dtype": "F32", "shape": [2**62, 4, 256], "data_offsets": [0, 0]}}), ST, "body"),
        ("shape overflow v2", V2, json.dumps(v2_body(info, navi={"shape": [2**62, 4, 256], "datatype": "FP32", "data": []})).encode(), JSON, "navi"),
        # 3. unexpected types
        ("dtype list", "/plan", json.dumps(scene(info, map={"tokens": {"b64": "", "shape": [0], "dtype": ["float32"]}})).encode(), JSON, "scene.map.tokens"),
        ("dtype dict", "/plan", json.dumps(scene(info, map={"tokens": {"b64": "", "shape": [0], "dtype": {}}})).encode(), JSON, "scene.map.tokens"),
        ("400-digit integer", "/plan", json.dumps(scene(info, map={"tokens": [[10**400] * d]})).encode(), JSON, "scene.map.tokens"),
        ("uint8 300", "/plan", json.dumps({"images": np.full(info["image_shape"], 300).tolist(), "navi": 0, "ego_state": [1, 0, 0, 0, 0]}).encode(), JSON, "images"),
        ("uint8 -1", "/plan", json.dumps({"images": np.full(info["image_shape"], -1).tolist(), "navi": 0, "ego_state": [1, 0, 0, 0, 0]}).encode(), JSON, "images"),
        ("v2 float binary_data_size", V2, json.dumps(v2_body(info, navi={"shape": [1, 6], "datatype": "FP32", "parameters": {"binary_data_size": 24.0}})).encode(), JSON, "navi"),
        ("v2 navi shape []", V2, json.dumps(v2_body(info, navi={"shape": [], "datatype": "FP32", "data": [1]})).encode(), JSON, "navi"),
        ("v2 batch 0", V2, json.dumps(v2_body(info, navi={"shape": [0, 6], "datatype": "FP32", "data": []})).encode(), JSON, "navi"),
        ("v2 header length not a number", V2, json.dumps(v2_body(info)).encode(), {**JSON, "Inference-Header-Content-Length": "abc"}, "Inference-Header-Content-Length"),
        ("v2 header length too long", V2, json.dumps(v2_body(info)).encode(), {**JSON, "Inference-Header-Content-Length": "99999999"}, "Inference-Header-Content-Length"),
        # 4. decompression bomb
        ("png bomb", "/plan", json.dumps({"images": [b64(png_header_only(20000, 20000)).decode()] * frames, "navi": 0, "ego_state": [1, 0, 0, 0, 0]}).encode(), JSON, "images[0]"),
        # 5. empty groups
        ("empty group json", "/plan", json.dumps(scene(info, map={"tokens": []})).encode(), JSON, "scene.map.tokens"),
        ("empty group b64", "/plan", json.dumps(scene(info, map={"tokens": {"b64": "", "shape": [0, d], "dtype": "float32"}})).encode(), JSON, "scene.map.tokens"),
        ("empty group v2", V2, json.dumps(v2_body(info, map_tokens={"shape": [1, 0, d], "datatype": "FP32", "data": []}, map_mask={"shape": [1, 0], "datatype": "BOOL", "data": []})).encode(), JSON, "map"),
        # 9. envelope for the router's own errors
        ("unknown path", "/nope", b"{}", JSON, None),
        # 14. found by an adversarial probe: once 500s, wrong fields, or silent acceptance
        ("v2 header length a unicode digit", V2, json.dumps(v2_body(info)).encode(), {**JSON, "Inference-Header-Content-Length": "\u00b2".encode("latin-1")}, "Inference-Header-Content-Length"),
        ("v2 header length that lies", V2, json.dumps(v2_body(info)).encode(), {**JSON, "Inference-Header-Content-Length": str(len(json.dumps(v2_body(info))) - 3)}, "Inference-Header-Content-Length"),
        ("5000-digit integer, v2", V2, json.dumps(v2_body(info)).replace("[20, 0, 0, 0, 0]", "[" + "1" * 5000 + ", 0, 0, 0, 0]").encode(), JSON, None),
        ("5000-digit integer, safetensors metadata", "/plan", safetensors_body({"__metadata__": {"top_k": "1" * 5000}}), ST, "top_k"),
        ("navi true", "/plan", json.dumps({**scene(info), "navi": True}).encode(), JSON, "navi"),
        ("top_k true", "/plan", json.dumps({**scene(info), "top_k": True}).encode(), JSON, "top_k"),
        ("top_k a string", "/plan", json.dumps({**scene(info), "top_k": "5"}).encode(), JSON, "top_k"),
        ("v2 bool mask as strings", V2, json.dumps(v2_body(info, map_mask={"shape": [1, info["scene_groups"][0]["default_size"]], "datatype": "BOOL", "data": ["false"] * info["scene_groups"][0]["default_size"]})).encode(), JSON, "map_mask"),
        ("v2 numbers as strings", V2, json.dumps(v2_body(info, ego_state={"shape": [1, 5], "datatype": "FP32", "data": ["20", 0, 0, 0, 0]})).encode(), JSON, "ego_state"),
        ("v2 input given twice", V2, json.dumps({"inputs": v2_body(info)["inputs"] + v2_body(info)["inputs"][-1:]}).encode(), JSON, "ego_state"),
        ("v2 bytes after the binary tensors", V2, json.dumps(v2_body(info)).encode() + b"\0" * 8, {**JSON, "Inference-Header-Content-Length": str(len(json.dumps(v2_body(info))))}, "inputs"),
        ("b64 tensor without dtype", "/plan", json.dumps(scene(info, map={"tokens": {"b64": "", "shape": [0]}})).encode(), JSON, "scene.map.tokens.dtype"),
        ("ego_state with a string", "/plan", json.dumps({**scene(info), "ego_state": [1, 2, "x", 4, 5]}).encode(), JSON, "ego_state.2"),
        ("gzip body", "/plan", json.dumps(scene(info)).encode(), {**JSON, "Content-Encoding": "gzip"}, "Content-Encoding"),
        # 15. a v2 id is bounded as the /plan request_id is (it was echoed whatever its size)
        ("v2 id of 10,000 characters", V2, json.dumps({**v2_body(info), "id": "i" * 10_000}).encode(), JSON, "id"),
        ("request_id of 10,000 characters", "/plan", json.dumps({**scene(info), "request_id": "i" * 10_000}).encode(), JSON, "request_id"),
        # 13. safetensors refuses what JSON refuses
        ("safetensors unknown tensor", "/plan", safetensors_body({**st_ok, "bogus": {"dtype": "F32", "shape": [1], "data_offsets": [24, 28]}}, b"\0" * 28), ST, "bogus"),
        ("safetensors overlapping offsets", "/plan", safetensors_body({**st_ok, "ego_state": {"dtype": "F32", "shape": [5], "data_offsets": [0, 20]}}, b"\0" * 24), ST, "body"),
    ]  # fmt: skip


def test_bad_input_catalogue_answers_4xx_in_the_envelope(server, info):
    pid = server.proc.pid
    before = rss_mb(pid)
    failures = []
    for name, path, body, headers, field in catalogue(info):
        r = httpx.post(server.url + path, content=body, headers=headers, timeout=30)
        err = r.json() if r.headers.get("content-type", "").startswith("application/json") else None
        # /plan's envelope nests its fields under "error"; /v2's carries the message there (the
        # protocol's form) and the rest beside it.
        if err is not None and path.startswith("/v2"):
            message = err.pop("error", None)
            err = {**err, "message": message} if isinstance(message, str) else None
        elif err is not None:
            err = err.get("error")
        ok = (
            400 <= r.status_code < 500
            and err is not None
            and set(err) == {"code", "type", "message", "field", "request_id"}
            # the field as a client names it, without pydantic's union members
            and not any(tag in (err["field"] or "") for tag in ("list[", "dict[", "B64Tensor", "function-"))
        )
        if not ok or (field is not None and field not in (err["field"] or "")):
            failures.append((name, path, r.status_code, r.text[:300]))
    assert not failures, "\n".join(map(str, failures))
    r = httpx.get(server.url + "/plan", timeout=5)  # 405, enveloped, with Allow
    assert (
        r.status_code == 405
        and r.json()["error"]["type"] == "method_not_allowed"
        and "POST" in r.headers["allow"]
    )
    assert httpx.get(server.url + "/readyz").status_code == 200
    assert httpx.post(server.url + "/plan", json=scene(info), timeout=30).status_code == 200
    # Media types are case-insensitive; a v2 navi may be a class index as /plan's may.
    upper = {"content-type": "Application/JSON"}
    assert httpx.post(server.url + "/plan", content=json.dumps(scene(info)), headers=upper).status_code == 200
    index = v2_body(info, navi={"shape": [1], "datatype": "INT64", "data": [0]})
    r = httpx.post(server.url + V2, json=index, timeout=30)
    assert (
        r.status_code == 200
        and r.json() == httpx.post(server.url + V2, json=v2_body(info), timeout=30).json()
    )
    # A request id in safetensors metadata is text, whatever it looks like.
    d = info["scene_groups"][0]["d_model"]
    tensors, offset = {}, 0
    for g in info["scene_groups"]:
        size = g["default_size"] * d * 4
        tensors[f"{g['name']}_tokens"] = {
            "dtype": "F32",
            "shape": [g["default_size"], d],
            "data_offsets": [offset, offset + size],
        }
        offset += size
    meta = {"navi": "follow_lane", "ego_state": "[20, 0, 0, 0, 0]", "request_id": "123"}
    body = safetensors_body({"__metadata__": meta, **tensors}, b"\0" * offset)
    r = httpx.post(server.url + "/plan", content=body, headers=ST, timeout=30)
    assert r.status_code == 200 and r.json()["request_id"] == "123", r.text
    assert rss_mb(pid) - before < 100
    metrics = httpx.get(server.url + "/metrics").text
    assert 'status_class="5xx"' not in metrics
    assert 'route="/openapi.json"' in metrics or httpx.get(server.url + "/openapi.json").status_code == 200


def test_openapi_and_docs_have_their_own_metric_label(server):
    httpx.get(server.url + "/openapi.json")
    httpx.get(server.url + "/docs")
    metrics = httpx.get(server.url + "/metrics").text
    assert 'route="/openapi.json"' in metrics and 'route="/docs"' in metrics


def test_chunked_upload_over_the_limit_is_refused_while_reading(server):
    """400 MB sent chunked (no Content-Length): 413 after the limit, RSS grows by far less."""
    pid = server.proc.pid
    before = rss_mb(pid)
    peak = before
    chunk = b"x" * (1 << 20)
    sock = socket.create_connection(("127.0.0.1", server.port))
    sock.sendall(
        b"POST /plan HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nTransfer-Encoding: chunked\r\n\r\n"
    )
    sent = 0
    try:
        while sent < 400 << 20:
            sock.sendall(b"%x\r\n" % len(chunk) + chunk + b"\r\n")
            sent += len(chunk)
            if sent % (32 << 20) == 0:
                peak = max(peak, rss_mb(pid))
    except (BrokenPipeError, ConnectionResetError):
        pass  # the server answered and closed: what we want
    sock.settimeout(5)
    try:
        answer = sock.recv(4096)
    except (ConnectionResetError, TimeoutError):
        answer = b""
    sock.close()
    peak = max(peak, rss_mb(pid))
    assert sent < 400 << 20 or answer.startswith(b"HTTP/1.1 413"), answer[:200]
    if answer:
        assert answer.startswith(b"HTTP/1.1 413"), answer[:200]
    assert peak - before < 50, (before, peak)
    assert httpx.get(server.url + "/readyz").status_code == 200


def test_bodies_held_at_once_are_bounded_while_they_are_read(tiny_model_dir, info):
    """max_body_bytes bounds one body; max_buffered_body_bytes all of them together. Two clients
    stalled halfway through 1 MB bodies hold 2 of the 2.5 MB: a third 1 MB body is a 503 with
    Retry-After before it is read, a small plan is still served, and a stalled client that goes
    away gives its share back."""
    mb = 1 << 20
    srv = LiveServer(tiny_model_dir, max_body_bytes=mb, max_buffered_body_bytes=5 * mb // 2)
    big = {"content": b"x" * mb, "headers": JSON, "timeout": 30}
    stalled = []
    try:
        for _ in range(2):
            s = socket.create_connection(("127.0.0.1", srv.port))
            s.sendall(
                b"POST /plan HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
                b"Content-Length: %d\r\n\r\n" % mb + b"x" * (mb // 2)
            )
            stalled.append(s)
        for _ in range(100):  # until the server has read both stalled requests' headers
            refused = httpx.post(srv.url + "/plan", **big)
            if refused.status_code != 400:
                break
            time.sleep(0.1)
        assert refused.status_code == 503, refused.text
        assert refused.headers["retry-after"] == "1"
        error = refused.json()["error"]
        assert error["type"] == "overloaded" and "max_buffered_body_bytes" in error["message"]
        assert httpx.post(srv.url + "/plan", json=scene(info), timeout=30).status_code == 200
        stalled.pop().close()
        for _ in range(50):  # the server sees the disconnect on its next read
            answer = httpx.post(srv.url + "/plan", **big)
            if answer.status_code != 503:
                break
            time.sleep(0.1)
        assert answer.status_code == 400, answer.text  # read whole, then refused as not JSON
        metrics = httpx.get(srv.url + "/metrics").text
        refusals = re.search(r'vadv2_rejections_total\{reason="body_budget"\} (\S+)', metrics)
        assert refusals and float(refusals.group(1)) >= 1, metrics[-2000:]
    finally:
        for s in stalled:
            s.close()
        srv.stop()


def _send_and_read(port: int, data: bytes) -> bytes:
    sock = socket.create_connection(("127.0.0.1", port))
    sock.settimeout(10)
    with contextlib.suppress(BrokenPipeError, ConnectionResetError):
        sock.sendall(data)  # the server may answer and close while we are still sending
    try:
        return sock.recv(4096)
    except ConnectionResetError:
        return b""
    finally:
        sock.close()


def _responses(sock: socket.socket, count: int) -> list[bytes]:
    """The status lines of the next `count` responses on a connection (each has a content-length)."""
    data, statuses = b"", []
    while len(statuses) < count:
        head, sep, rest = data.partition(b"\r\n\r\n")
        if sep:
            length = int(re.search(rb"content-length: (\d+)", head, re.I).group(1))
            if len(rest) >= length:
                statuses.append(head.split(b"\r\n", 1)[0])
                data = rest[length:]
                continue
        chunk = sock.recv(65536)
        if not chunk:
            break
        data += chunk
    return statuses


def test_request_headers_over_the_limit_are_431_while_they_arrive(server, info):
    """httptools buffers a request's headers (and chunked trailers) whole: one 80 MB header line
    took the server from 206 to 356 MB. Past max_header_bytes (64 KiB) the answer is 431 in the
    envelope and RSS stays put: an endless line, 100 KB of headers in one write (the exact count at
    the end of the headers) and an endless trailer. Not counted as headers: a body sent in the
    same write as small headers, and a pipelined request's headers arriving in the same read as
    the previous request's body."""
    before = rss_mb(server.proc.pid)
    answer = _send_and_read(server.port, b"GET /healthz HTTP/1.1\r\nHost: x\r\nX: " + b"a" * (32 << 20))
    assert answer.startswith(b"HTTP/1.1 431"), answer[:200]
    assert json.loads(answer.split(b"\r\n\r\n", 1)[1])["error"]["type"] == "headers_too_large"
    many = b"".join(b"X-%d: %s\r\n" % (i, b"v" * 60) for i in range(1400))  # 1,400 headers, 100 KB
    answer = _send_and_read(server.port, b"GET /healthz HTTP/1.1\r\nHost: x\r\n" + many + b"\r\n")
    assert answer.startswith(b"HTTP/1.1 431"), answer[:200]
    trailer = b"POST /plan HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nTransfer-Encoding: chunked\r\n\r\n"
    answer = _send_and_read(server.port, trailer + b"2\r\n{}\r\n0\r\nX: " + b"a" * (32 << 20))
    assert answer == b"" or answer.startswith(b"HTTP/1.1 431"), answer[:200]  # closed, or 431 first
    assert rss_mb(server.proc.pid) - before < 30
    body = json.dumps(
        scene(info, map={"tokens": np.full((600, info["scene_groups"][0]["d_model"]), 0.5).tolist()})
    ).encode()
    assert len(body) > 64 << 10  # more than max_header_bytes, in one write with the headers
    head = b"POST /plan HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: %d\r\n\r\n"
    answer = _send_and_read(server.port, head % len(body) + body)
    assert answer.startswith(b"HTTP/1.1 422") or answer.startswith(b"HTTP/1.1 200"), answer[:200]
    with socket.create_connection(("127.0.0.1", server.port)) as sock:
        sock.settimeout(30)
        sock.sendall(head % len(body) + body + b"GET /healthz HTTP/1.1\r\nHo")
        time.sleep(0.3)
        sock.sendall(b"st: x\r\n\r\n")
        statuses = _responses(sock, 2)
    assert len(statuses) == 2 and b"431" not in b"".join(statuses), statuses
    assert statuses[1] == b"HTTP/1.1 200 OK", statuses
    assert httpx.get(server.url + "/readyz").status_code == 200


def health_while_big_bodies_decode(srv, info) -> tuple[list[float], list[float]]:
    """/healthz latencies, polled every 10 ms while four ~15 MB JSON bodies (422: M > 1024) are
    posted at once, and the four posts' own durations."""
    d = info["scene_groups"][0]["d_model"]
    rows = (15 << 20) // (d * 8)
    big = json.dumps(scene(info, map={"tokens": np.full((rows, d), 0.1234).tolist()})).encode()
    latencies, posts, done = [], [], threading.Event()

    def post_big():
        start = time.perf_counter()
        httpx.post(srv.url + "/plan", content=big, headers=JSON, timeout=120)
        posts.append(time.perf_counter() - start)

    threads = [threading.Thread(target=post_big) for _ in range(4)]
    with httpx.Client(base_url=srv.url, timeout=60) as client:
        client.get("/healthz")
        for t in threads:
            t.start()
        watcher = threading.Thread(target=lambda: ([t.join() for t in threads], done.set()))
        watcher.start()
        while not done.is_set():
            start = time.perf_counter()
            assert client.get("/healthz").status_code == 200
            latencies.append(time.perf_counter() - start)
            time.sleep(0.01)
    return latencies, posts


def stalled_share(latencies: list[float], posts: list[float]) -> float:
    """The share of the posts' window that health probes spent stalled, a stall being a wait of
    over a tenth of this run's fastest post (one upload, one decode). A yardstick from the same
    run, not a wall-clock bound, so a slow or busy machine moves both sides. Measured here (Xeon,
    2 cores): 0.0 with the decode workers, 0.9 when the server process decodes every body; a
    busy machine's one-off hiccup (0.5 s seen once in CI) stays well under a half."""
    bar = min(posts) / 10
    return sum(t for t in latencies if t > bar) / max(posts)


def test_health_answers_while_large_bodies_decode(server, info):
    """Four ~15 MB bodies decoding at once leave /healthz answering (before the decode pool, one
    such body stalled it for 1.2 s)."""
    latencies, posts = health_while_big_bodies_decode(server, info)
    assert len(latencies) >= 10
    assert stalled_share(latencies, posts) < 0.5, (sorted(latencies)[-5:], posts)


def test_the_health_probe_sees_a_loop_that_decodes_inline(tiny_model_dir):
    """The check above can fail: with every body decoded in the server process it does."""
    srv = LiveServer(tiny_model_dir, max_batch_size=1, inline_decode_bytes=64 << 20)
    try:
        info = httpx.get(srv.url + "/model").json()
        latencies, posts = health_while_big_bodies_decode(srv, info)
    finally:
        srv.stop()
    assert stalled_share(latencies, posts) > 0.5, (sorted(latencies)[-5:], posts)


def test_client_disconnects_are_counted_apart_and_not_logged_as_errors(tiny_model_dir):
    srv = LiveServer(tiny_model_dir, max_batch_size=1)
    try:
        info = httpx.get(srv.url + "/model").json()
        body = json.dumps(scene(info)).encode()
        for _ in range(3):  # mid-body: half the announced body, then gone
            s = socket.create_connection(("127.0.0.1", srv.port))
            s.sendall(
                b"POST /plan HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: %d\r\n\r\n"
                % len(body)
            )
            s.sendall(body[: len(body) // 2])
            time.sleep(0.2)
            s.close()
        time.sleep(0.5)
        metrics = httpx.get(srv.url + "/metrics").text
        assert 'vadv2_client_disconnects_total{route="/plan"} 3.0' in metrics
        assert 'status_class="5xx"' not in metrics
        assert httpx.post(srv.url + "/plan", content=body, headers=JSON).status_code == 200
    finally:
        log = srv.stop()
    assert "Traceback" not in log and '"level": "error"' not in log
    assert log.count('"msg": "client disconnected"') == 3


def test_slow_clients_are_cut_off_and_others_still_served(server, info):
    """200 connections sending their headers a byte at a time are closed after header_timeout_s
    (1 s here); a normal request succeeds meanwhile."""
    socks = []
    for _ in range(200):
        s = socket.create_connection(("127.0.0.1", server.port))
        s.sendall(b"POST /plan HTTP/1.1\r\nHo")
        socks.append(s)
    assert httpx.post(server.url + "/plan", json=scene(info), timeout=30).status_code == 200
    time.sleep(2.5)
    closed = 0
    for s in socks:
        s.settimeout(2)
        try:
            closed += s.recv(1) == b""
        except ConnectionResetError:
            closed += 1  # closed by the server with a reset: as good
        except TimeoutError:
            pass
        s.close()
    assert closed == 200


def test_sigterm_exits_0_after_draining(tiny_model_dir):
    srv = LiveServer(tiny_model_dir)
    srv.proc.send_signal(signal.SIGTERM)
    srv.proc.communicate(timeout=60)
    assert srv.proc.returncode == 0


@pytest.mark.parametrize(
    "damage",
    [
        "no_planner_spec",
        "old_schema",
        "bad_config",
        "zero_heads",
        "pickled_vocabulary",
        "nan_vocabulary",
        "corrupt_graph",
        "swapped_graph",
        "wrong_checksum",
        "outside_path",
    ],
)
def test_bad_model_directory_is_one_line_and_exit_2(tiny_model_dir, tmp_path, damage):
    import shutil

    from vadv2.contract.manifest import sha256_file

    model = tmp_path / "model"
    shutil.copytree(tiny_model_dir, model)
    manifest = json.loads((model / "manifest.json").read_text())
    if damage == "no_planner_spec":
        del manifest["planner"]
    elif damage == "old_schema":
        manifest["manifest_schema"] = 1
    elif damage == "bad_config":
        manifest["config"]["scene_groups"] = [{"name": "map", "size": 16}]  # no agent or image group
    elif damage == "zero_heads":
        manifest["config"]["num_heads"] = 0  # was a ZeroDivisionError traceback
    elif damage == "pickled_vocabulary":
        np.save(model / "vocabulary.npy", np.array([{"a": 1}], dtype=object), allow_pickle=True)
        manifest["files"]["vocabulary"]["sha256"] = sha256_file(model / "vocabulary.npy")
    elif damage == "nan_vocabulary":
        vocab = np.load(model / "vocabulary.npy")
        vocab[0, 0, 0] = np.nan
        np.save(model / "vocabulary.npy", vocab)
        manifest["files"]["vocabulary"]["sha256"] = sha256_file(model / "vocabulary.npy")
    elif damage == "outside_path":  # a planner outside the model directory, its checksum right
        outside = tmp_path / "elsewhere.onnx"
        shutil.copy(model / manifest["files"]["planner"]["path"], outside)
        manifest["files"]["planner"]["path"] = "../elsewhere.onnx"
    elif damage in ("corrupt_graph", "swapped_graph"):
        path = model / manifest["files"]["planner"]["path"]
        if damage == "corrupt_graph":
            path.write_bytes(b"not an onnx graph")
        else:  # the encoder where the planner should be: loads, then fails every request
            shutil.copy(model / manifest["files"]["encoder"]["path"], path)
        manifest["files"]["planner"]["sha256"] = sha256_file(path)
        for key in list(manifest["files"]):
            if key.startswith("planner") and key != "planner":
                del manifest["files"][key]
    # Each damage meets its own check: the combined checksum is redone, but for the one that
    # damages it.
    combined = "".join(f["sha256"] for f in manifest["files"].values())
    manifest["checksum"] = (
        "0" * 64 if damage == "wrong_checksum" else hashlib.sha256(combined.encode()).hexdigest()
    )
    (model / "manifest.json").write_text(json.dumps(manifest))
    out = subprocess.run([sys.executable, "-m", "vadv2.service.cli", "--model-dir", str(model)],
                         capture_output=True, text=True, timeout=120, env={**os.environ})  # fmt: skip
    assert out.returncode == 2
    lines = (out.stdout + out.stderr).strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in lines[0] and str(model) in lines[0], lines
    expected = {
        "zero_heads": "num_heads",
        "nan_vocabulary": "NaN",
        "swapped_graph": "inputs",
        "wrong_checksum": "combined checksum",
        "outside_path": "inside the model directory",
    }
    assert expected.get(damage, "") in lines[0], lines


def test_an_x_request_id_beyond_the_body_fields_bound_is_not_echoed(server):
    """The body's request_id is bounded at 128 characters; the header was echoed whole into every
    error envelope (60 KB of it). Within the bound it is still echoed."""

    def echoed(value: str):
        r = httpx.post(server.url + "/plan", content=b"{}", headers={**JSON, "x-request-id": value})
        assert r.status_code == 422
        return r.json()["error"]["request_id"]

    assert echoed("trace-42") == "trace-42"
    assert echoed("a" * 128) == "a" * 128
    assert echoed("a" * 60_000) is None


def test_a_decode_worker_killed_under_load_costs_no_request(tiny_model_dir, info):
    """A dead decode worker breaks the whole pool: that was a 500 with two tracebacks. Now the pool
    restarts once and the request decodes on the new one."""
    srv = LiveServer(tiny_model_dir, max_batch_size=1)
    try:
        d = info["scene_groups"][0]["d_model"]
        big = json.dumps(scene(info, map={"tokens": np.full((1000, d), 0.25).tolist()})).encode()
        assert len(big) > 128 << 10  # decoded in a worker
        first = httpx.post(srv.url + "/plan", content=big, headers=JSON, timeout=60).status_code
        children = subprocess.run(["pgrep", "-P", str(srv.proc.pid)], capture_output=True, text=True)
        workers = [
            int(pid)
            for pid in children.stdout.split()
            if "resource_tracker" not in Path(f"/proc/{pid}/cmdline").read_text()
        ]
        assert len(workers) == 2, workers  # decode_workers
        os.kill(workers[0], signal.SIGKILL)
        time.sleep(0.5)  # the pool sees its worker gone
        answers = [
            httpx.post(srv.url + "/plan", content=big, headers=JSON, timeout=60).status_code for _ in range(3)
        ]
        assert answers == [first] * 3, (first, answers)
    finally:
        log = srv.stop()
    assert "Traceback" not in log and "internal error" not in log, log[-3000:]
    assert log.count("restarting the decode pool") == 1
