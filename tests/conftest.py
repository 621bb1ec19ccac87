import os

import pytest

os.environ.setdefault("WANDB_MODE", "disabled")

from helpers import RES, ServerProcess, free_port  # noqa: E402

from envs import make_env  # noqa: E402


@pytest.fixture
def env():
    e = make_env("ideal", resolution=RES, seed=0)
    yield e
    e.close()


@pytest.fixture
def fold_server(tmp_path):
    """Factory: ``fold_server(*args)`` starts a server on a free loopback port; all are stopped at the end."""
    started: list[ServerProcess] = []

    def start(*args: str, port: int | None = None, env: dict | None = None, timeout: float = 240.0) -> tuple[ServerProcess, str]:
        port = port or free_port()
        server = ServerProcess([*args, f"--port={port}"], tmp_path / f"server_{port}.log", env)
        started.append(server)
        server.start(timeout)
        return server, f"tcp://127.0.0.1:{port}"

    yield start
    for s in started:
        s.stop()
