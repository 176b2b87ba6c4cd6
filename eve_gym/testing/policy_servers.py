"""Policy servers for tests on loopback: a websocket server whose handler the test writes, and
helpers to start and stop a server process (``eve-serve-policy`` or a script) and read its url."""

from __future__ import annotations

import asyncio
import socket
import subprocess
import threading

__all__ = ["ScriptedServer", "free_port", "start_server", "stop"]


def free_port() -> int:
    """A TCP port free on 127.0.0.1 now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_server(cmd: list[str], cwd=None) -> tuple[subprocess.Popen, str]:
    """Starts a server process; returns it and its url once it prints ``eve-serve-policy: serving ... on URL``."""
    proc = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, text=True, cwd=cwd
    )
    lines = []
    for line in proc.stdout:
        lines.append(line)
        if "eve-serve-policy: serving" in line:
            url = line.split(" on ")[1].split()[0]
            # keep draining the pipe so the server never blocks on a full stdout
            threading.Thread(target=lambda: [None for _ in proc.stdout], daemon=True).start()
            return proc, url
    proc.wait(timeout=10)
    raise RuntimeError(f"server exited with {proc.returncode}: {''.join(lines)[-3000:]}")


def stop(proc: subprocess.Popen) -> None:
    """Terminates a server process (kills it after 10 s)."""
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


class ScriptedServer:
    """A websocket server on loopback whose handler the test writes (misbehaving or minimal servers).

    Example::

        async def handler(ws):
            await ws.send(metadata_bytes)
            async for msg in ws:
                await ws.send(reply_bytes)

        with ScriptedServer(handler) as server:
            policy = RemoteChunkPolicy(server.url)
    """

    def __init__(self, handler) -> None:
        self.handler, self.port = handler, None
        self._ready, self._loop, self._stop = threading.Event(), None, None
        self._thread = threading.Thread(target=lambda: asyncio.run(self._main()), daemon=True)

    async def _main(self) -> None:
        from websockets.asyncio.server import serve  # noqa: PLC0415  optional extra: remote (websockets)

        self._loop, self._stop = asyncio.get_running_loop(), asyncio.Event()
        async with serve(self.handler, "127.0.0.1", 0, compression=None, max_size=None) as server:
            self.port = server.sockets[0].getsockname()[1]
            self._ready.set()
            await self._stop.wait()

    @property
    def url(self) -> str:
        return f"ws://127.0.0.1:{self.port}"

    def __enter__(self) -> ScriptedServer:
        self._thread.start()
        if not self._ready.wait(30):
            raise RuntimeError("scripted server did not start")
        return self

    def __exit__(self, *exc) -> None:
        self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(10)
