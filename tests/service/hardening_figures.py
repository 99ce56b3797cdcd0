"""The reliability figures (docs/reliability.md) against a real vadv2-serve on loopback (a measurement, not a test):

    python -m tests.service.hardening_figures MODEL_DIR

Prints the server's RSS growth while a 400 MB chunked upload is refused, while 40 clients each hold
15 MB of an unfinished 16 MB body, and while a 32 MB header line is refused; /healthz latency
while four ~15 MB JSON bodies decode; and the exit status after SIGTERM."""

from __future__ import annotations

import json
import signal
import socket
import sys
import threading
import time

import httpx
import numpy as np

from tests.conftest import LiveServer
from tests.service.test_hardening import rss_mb, scene


def stream_until_refused(
    server: LiveServer, head: bytes, piece: bytes, megabytes: int
) -> tuple[int, bytes, float, float]:
    """Sends `head`, then 1 MB `piece`s until `megabytes` have gone or the server closes: (MB sent,
    the start of its answer, RSS before, peak RSS)."""
    pid = server.proc.pid
    before = peak = rss_mb(pid)
    sock = socket.create_connection(("127.0.0.1", server.port))
    sent = 0
    try:
        sock.sendall(head)
        while sent < megabytes:
            sock.sendall(piece)
            sent += 1
            if sent % 16 == 0:
                peak = max(peak, rss_mb(pid))
    except OSError:  # the server closed the connection after refusing
        pass
    sock.settimeout(5)
    try:
        answer = sock.recv(200)
    except OSError:
        answer = b""
    sock.close()
    return sent, answer[:12], before, max(peak, rss_mb(pid))


def chunked_upload(server: LiveServer, megabytes: int = 400) -> str:
    """Streams a chunked body far over the limit; the server must refuse it while reading."""
    head = b"POST /plan HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nTransfer-Encoding: chunked\r\n\r\n"
    sent, answer, before, peak = stream_until_refused(
        server, head, b"%x\r\n" % (1 << 20) + b"x" * (1 << 20) + b"\r\n", megabytes
    )
    return (
        f"chunked {megabytes} MB: sent {sent} MB, answer {answer!r}, RSS {before:.0f} -> peak {peak:.0f} MB"
    )


def header_line(server: LiveServer, megabytes: int = 32) -> str:
    head = b"GET /healthz HTTP/1.1\r\nHost: x\r\nX: "
    sent, answer, before, peak = stream_until_refused(server, head, b"a" * (1 << 20), megabytes)
    return f"header line of {megabytes} MB: sent {sent} MB, answer {answer!r}, RSS {before:.0f} -> peak {peak:.0f} MB"


def stalled_bodies(server: LiveServer, clients: int = 40) -> str:
    """Many clients each stop 1 MB short of a 16 MB body: max_buffered_body_bytes bounds them all."""
    pid = server.proc.pid
    before = rss_mb(pid)
    head = b"POST /plan HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: %d\r\n\r\n"
    socks = []
    for _ in range(clients):
        sock = socket.create_connection(("127.0.0.1", server.port))
        sock.sendall(head % (16 << 20) + b"x" * (15 << 20))
        socks.append(sock)
    time.sleep(2)
    held = rss_mb(pid)
    metrics = httpx.get(server.url + "/metrics").text
    refused = next((line.split()[-1] for line in metrics.splitlines() if 'reason="body_budget"' in line
                    and line.startswith("vadv2_rejections_total")), "0")  # fmt: skip
    for sock in socks:
        sock.close()
    return f"{clients} clients holding 15 MB of 16 MB bodies: RSS {before:.0f} -> {held:.0f} MB, {refused} refused up front"


def health_under_large_bodies(server: LiveServer, info: dict, bodies: int = 4) -> str:
    d = info["scene_groups"][0]["d_model"]
    big = json.dumps(
        scene(info, map={"tokens": np.full(((15 << 20) // (d * 8), d), 0.1234).tolist()})
    ).encode()

    def post():
        httpx.post(
            server.url + "/plan", content=big, headers={"content-type": "application/json"}, timeout=120
        )

    senders = [threading.Thread(target=post) for _ in range(bodies)]
    latency = []
    with httpx.Client(base_url=server.url) as client:
        client.get("/healthz")
        for t in senders:
            t.start()
        while any(t.is_alive() for t in senders):
            start = time.perf_counter()
            client.get("/healthz")
            latency.append(time.perf_counter() - start)
            time.sleep(0.005)
    ms = np.array(latency) * 1e3
    return (
        f"/healthz during {bodies} x {len(big) / 1e6:.1f} MB bodies: n={len(ms)} p50={np.percentile(ms, 50):.1f} ms "
        f"p99={np.percentile(ms, 99):.1f} ms max={ms.max():.1f} ms"
    )


def main(model_dir: str) -> None:
    server = LiveServer(model_dir)
    info = httpx.get(server.url + "/model").json()
    print(chunked_upload(server))
    print(header_line(server))
    print(stalled_bodies(server))
    print(health_under_large_bodies(server, info))
    server.proc.send_signal(signal.SIGTERM)
    server.proc.communicate(timeout=60)
    print("SIGTERM exit status", server.proc.returncode)


if __name__ == "__main__":
    main(sys.argv[1])
