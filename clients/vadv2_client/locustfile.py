"""Locust load test for teams who prefer Locust: `locust -f $(python -c "import vadv2_client.locustfile as m; print(m.__file__)") --host http://127.0.0.1:8000`.

Each user posts the binary encoded-scene payload the SDK sends (VADV2_PAYLOAD=json or images
to change it) and waits VADV2_WAIT seconds (default 0) between requests."""

from __future__ import annotations

import os

import httpx
from locust import HttpUser, between, events, task

from vadv2_client.loadtest import make_payloads

PAYLOADS: list = []


@events.test_start.add_listener
def _load_payloads(environment, **_):
    info = httpx.get(environment.host + "/model", timeout=5).json()
    PAYLOADS.extend(
        make_payloads(info, os.environ.get("VADV2_PAYLOAD", "binary"), os.environ.get("VADV2_DATA"))
    )


class Planner(HttpUser):
    wait_time = between(0, float(os.environ.get("VADV2_WAIT", "0")))

    @task
    def plan(self):
        payload = PAYLOADS[self.environment.runner.user_count % len(PAYLOADS)] if PAYLOADS else None
        if payload is None:
            return
        with self.client.post(
            "/plan", data=payload.content, headers=payload.headers, catch_response=True
        ) as r:
            if r.status_code == 429:
                r.failure("429 overloaded")
