"""Shared fixtures: small real artifacts made by our own code."""

from __future__ import annotations

import os

import numpy as np
import pytest

os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")


def synthetic_batch(config, batch_size: int = 4, seed: int = 0) -> dict:
    """A random but well-formed training batch for `config` (torch tensors)."""
    import torch

    g = torch.Generator().manual_seed(seed)
    t, a, m = config.num_waypoints, config.group_size("agent") + 2, config.group_size("map") + 1
    b = batch_size
    boxes = torch.cat(
        [
            torch.rand(b, a, 2, generator=g) * 40 - 10,
            torch.full((b, a, 2), 5.0),
            torch.ones(b, a, 1),
            torch.zeros(b, a, 1),
        ],
        -1,
    )
    boxes[..., 3] = 2.0
    batch = {
        "images": torch.randint(
            0,
            256,
            (b, config.image_history, config.image_height, config.image_width),
            dtype=torch.uint8,
            generator=g,
        ),
        "navi": torch.nn.functional.one_hot(
            torch.randint(0, len(config.navi_classes), (b,), generator=g), len(config.navi_classes)
        ).float(),
        "ego_state": torch.randn(b, len(config.ego_state_fields), generator=g),
        "target_index": torch.randint(0, config.vocab_size, (b,), generator=g),
        "target_trajectory": torch.randn(b, t, 2, generator=g),
        "conflict": torch.rand(b, config.vocab_size, generator=g) < 0.2,
        "agent_boxes": boxes,
        "agent_velocity": torch.randn(b, a, 2, generator=g),
        "agent_future": torch.randn(b, a, t, 2, generator=g).cumsum(2),
        "agent_future_valid": torch.ones(b, a, t, dtype=torch.bool),
        "agent_valid": torch.rand(b, a, generator=g) < 0.6,
        "map_points": torch.randn(b, m, config.map_points, 2, generator=g) * 10,
        "map_classes": torch.randint(0, len(config.map_classes), (b, m), generator=g),
        "map_valid": torch.rand(b, m, generator=g) < 0.7,
    }
    return batch


def random_vocabulary(config, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    steps = np.arange(1, config.num_waypoints + 1) * config.dt
    speed = rng.uniform(0, 30, (config.vocab_size, 1))
    lateral = rng.uniform(-4, 4, (config.vocab_size, 1))
    x = speed * steps
    y = lateral * (steps / steps[-1]) ** 2
    return np.stack([x, y], -1).astype(np.float32)


@pytest.fixture
def tiny():
    from vadv2.contract.config import tiny_config

    return tiny_config()


@pytest.fixture
def tiny_model(tiny):
    import torch

    from vadv2.models.model import VADv2

    torch.manual_seed(0)
    return VADv2(tiny, torch.from_numpy(random_vocabulary(tiny))).eval()


@pytest.fixture(scope="session")
def tiny_data(tmp_path_factory):
    """Real highway-env demonstrations at the tiny sensor size (vadv2-data --tiny)."""
    from vadv2.models.data.generate import main as generate

    out = tmp_path_factory.mktemp("demos")
    rc = generate(
        [
            "--out",
            str(out),
            "--tiny",
            "--train-episodes",
            "6",
            "--val-episodes",
            "2",
            "--test-episodes",
            "2",
            "--duration",
            "15",
            "--workers",
            "2",
            "--scenes",
            "highway-2lane,merge",
        ]
    )
    assert rc == 0
    return out


@pytest.fixture(scope="session")
def tiny_run(tiny_data, tmp_path_factory):
    """A tiny VADv2 trained for a few dozen steps by vadv2-train: the checkpoint the exporter and
    service tests use."""
    from vadv2.models.train import main as train

    out = tmp_path_factory.mktemp("run")
    rc = train(
        [
            "--data",
            str(tiny_data),
            "--out",
            str(out),
            "--tiny",
            "--epochs",
            "4",
            "--batch-size",
            "16",
            "--warmup-steps",
            "5",
            "--lr",
            "2e-3",
            "--val-samples",
            "64",
        ]
    )
    assert rc == 0
    return out


@pytest.fixture(scope="session")
def tiny_baseline(tiny_data, tiny_run, tmp_path_factory):
    """The deterministic baseline beside the tiny VADv2 (its vocabulary, a few steps): the
    closed-loop and open-loop tools refuse a probabilistic checkpoint in that role."""
    from vadv2.models.train import main as train

    out = tmp_path_factory.mktemp("det")
    argv = ["--data", str(tiny_data), "--out", str(out), "--planner", "deterministic", "--tiny"]
    argv += ["--vocabulary", str(tiny_run / "vocabulary.npy"), "--epochs", "1", "--batch-size", "16"]
    assert train([*argv, "--max-steps", "4", "--val-samples", "16"]) == 0
    return out / "best.pt"


@pytest.fixture(scope="session")
def tiny_checkpoint(tiny_run):
    return tiny_run / "best.pt"


@pytest.fixture(scope="session")
def tiny_checkpoint_b(tiny_data, tiny_run, tmp_path_factory):
    """The tiny model trained a second time (another seed, a few steps): a candidate version
    that plans differently from tiny_checkpoint."""
    from vadv2.models.train import main as train

    out = tmp_path_factory.mktemp("run_b")
    argv = ["--data", str(tiny_data), "--out", str(out), "--tiny", "--seed", "1", "--epochs", "1"]
    argv += ["--vocabulary", str(tiny_run / "vocabulary.npy"), "--batch-size", "16", "--lr", "2e-3"]
    assert train([*argv, "--max-steps", "6", "--val-samples", "16"]) == 0
    return out / "best.pt"


@pytest.fixture(scope="session")
def tiny_model_dir(tiny_checkpoint, tiny_data, tmp_path_factory):
    """The tiny checkpoint exported by vadv2-export (with the int8 planner written even below its parity gate, and offline-optimised graphs)."""
    from vadv2.exporter.export import main as export_main

    out = tmp_path_factory.mktemp("repo")
    assert (
        export_main(
            [
                str(tiny_checkpoint),
                "--out",
                str(out),
                "--force",
                "--optimize",
                "--data",
                str(tiny_data),
                "--parity-samples",
                "64",
            ]
        )
        == 0
    )
    return out / "vadv2" / "1"


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class LiveServer:
    """`vadv2-serve` in a subprocess on loopback."""

    def __init__(self, model_dir, **settings):
        import subprocess
        import sys
        import tempfile

        self.port, self.grpc_port = free_port(), free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.grpc_url = f"127.0.0.1:{self.grpc_port}"
        args = [sys.executable, "-m", "vadv2.service.cli"]
        if model_dir is not None:  # else settings name a model_repository
            args += ["--model-dir", str(model_dir)]
        args += [
            "--port",
            str(self.port),
            "--threads",
            "1",
            "--grpc-port",
            str(self.grpc_port),
        ]
        for k, v in settings.items():
            args += [f"--{k.replace('_', '-')}", str(v)]
        # The log goes to a file, not a pipe: nobody reads a pipe until stop(), and once its 64 KiB
        # buffer fills the server's next log write blocks its event loop (the full suite's traffic
        # did exactly that and the shared server stopped answering).
        self.log = tempfile.NamedTemporaryFile("w+", prefix="vadv2-serve-", suffix=".log")  # noqa: SIM115
        self.proc = subprocess.Popen(args, stdout=self.log, stderr=subprocess.STDOUT, text=True)
        self.wait_ready()

    def output(self) -> str:
        with open(self.log.name) as f:
            return f.read()

    def wait_ready(self, timeout: float = 60.0) -> None:
        import time

        import httpx

        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if self.proc.poll() is not None:
                raise RuntimeError(f"server exited: {self.output()}")
            try:
                if httpx.get(self.url + "/readyz", timeout=1).status_code == 200:
                    return
            except httpx.HTTPError:
                pass
            time.sleep(0.1)
        raise RuntimeError("server did not become ready")

    def stop(self) -> str:
        import signal

        self.proc.send_signal(signal.SIGTERM)
        self.proc.wait(timeout=30)
        out = self.output()
        self.log.close()
        return out


@pytest.fixture(scope="session")
def live_server(tiny_model_dir):
    server = LiveServer(tiny_model_dir, max_batch_size=8, max_queue_delay_ms=5)
    yield server
    server.stop()


@pytest.fixture(scope="session")
def info(live_server):
    """The shared server's GET /model."""
    import httpx

    return httpx.get(live_server.url + "/model").json()
