"""A real uvicorn server in a background thread, for end-to-end API and browser tests."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import replace

from server.app import serve
from server.settings import Settings


@contextmanager
def live_server(settings: Settings, timeout_s: float = 60.0, port: int = 0) -> Iterator[str]:
    """Serve the console on ``port`` (0: a free one); yields its base URL, shuts it down afterwards."""
    server = serve(replace(settings, host="127.0.0.1", port=port), ws="websockets-sansio")
    thread = threading.Thread(target=server.run, name="uvicorn", daemon=True)
    thread.start()
    t0 = time.monotonic()
    while not server.started:
        if time.monotonic() - t0 > timeout_s or not thread.is_alive():
            raise RuntimeError("the console did not start")
        time.sleep(0.05)
    port = server.servers[0].sockets[0].getsockname()[1]
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        server.should_exit = True
        thread.join(timeout=30)
