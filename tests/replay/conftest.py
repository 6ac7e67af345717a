"""The replay tests' real server on 127.0.0.1, stopped however the test ends."""
from __future__ import annotations

import pytest
from replaytest_utils import SMALL

from services.replay.server import ReplayServer, ServerConfig, TableConfig


@pytest.fixture
def serve():
    """start(max_size=64, **ServerConfig fields) -> (server, "127.0.0.1:port"): one table of
    SMALL sequences unless `tables` is given; on `port` if given (a test that restarts a
    server there takes it from free_port, which the kernel gives no connection), else any."""
    servers = []

    def start(max_size: int = 64, **kw) -> tuple[ReplayServer, str]:
        tables = kw.pop("tables", None) or [TableConfig(max_size=max_size, spec=SMALL)]
        srv = ReplayServer(ServerConfig(host="127.0.0.1", port=kw.pop("port", 0), tables=tables, **kw))
        port = srv.start()
        servers.append(srv)
        return srv, f"127.0.0.1:{port}"

    yield start
    for srv in servers:
        srv.stop(grace=1, checkpoint=False)
