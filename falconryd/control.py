"""The control socket: a unix-socket JSON-lines protocol, server and client.

One request line → one response line:

    → {"cmd": "status"}                 (optional "id", echoed back; other keys are arguments)
    ← {"ok": true, "result": {...}}
    ← {"ok": false, "error": "unknown command 'fly'; known: estop, land, ..."}

Bad JSON, a non-object, a missing or unknown command: an error response, and
the connection stays open. Ordinary commands run one at a time, in arrival
order, across all clients; urgent commands (`estop`) run the moment their
line is read, ahead of anything queued or running. Responses on one
connection keep the order of its requests.
"""

from __future__ import annotations

import asyncio
import contextlib
import inspect
import json
import logging
import os
import socket
import stat
from collections.abc import Awaitable, Callable, Mapping
from pathlib import Path
from typing import Any

from falconryd.errors import FalconrydError

log = logging.getLogger("falconryd.control")

MAX_LINE = 64 * 1024
Handler = Callable[[dict[str, Any]], Awaitable[Any] | Any]


class ControlError(FalconrydError):
    """The control socket cannot be served or reached, or a command was refused."""


class CommandError(ControlError):
    """A handler refuses a request; the message goes back to the client as the error."""


async def _call(handler: Handler, request: dict[str, Any]) -> Any:
    result = handler(request)
    if inspect.isawaitable(result):
        result = await result
    return result


class ControlServer:
    """Serves `commands` (name → handler(request) → JSON-able result) on a unix socket."""

    def __init__(
        self,
        path: str | Path,
        commands: Mapping[str, Handler],
        *,
        mode: int = 0o660,
        urgent: frozenset[str] = frozenset({"estop"}),
    ) -> None:
        self.path = Path(path)
        self.commands = dict(commands)
        self.mode = mode
        self.urgent = urgent
        self.served = 0
        self.errors = 0
        self._queue: asyncio.Queue[tuple[dict[str, Any], asyncio.Future[dict[str, Any]]]] = (
            asyncio.Queue()
        )
        self._server: asyncio.AbstractServer | None = None
        self._worker: asyncio.Task[None] | None = None
        self._conns: set[asyncio.Task[Any]] = set()

    # ------------------------------------------------------------------ lifetime

    def _prepare_path(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if self.path.exists() or self.path.is_symlink():
            if not stat.S_ISSOCK(self.path.lstat().st_mode):
                raise ControlError(f"daemon.control_socket {self.path}: exists and is not a socket")
            probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            try:
                probe.connect(str(self.path))
            except OSError:
                self.path.unlink()  # stale socket of a dead daemon
            else:
                raise ControlError(
                    f"daemon.control_socket {self.path}: another falconryd is listening there"
                )
            finally:
                probe.close()

    async def start(self) -> None:
        """Bind the socket (creating its directory) with `mode`, and start serving."""
        self._prepare_path()
        # Bind under a umask that already yields `mode`, so the socket is never more open.
        old = os.umask(0o777 & ~self.mode)
        try:
            self._server = await asyncio.start_unix_server(
                self._client, path=str(self.path), limit=MAX_LINE
            )
        except OSError as exc:
            raise ControlError(f"daemon.control_socket {self.path}: cannot bind: {exc}") from exc
        finally:
            os.umask(old)
        os.chmod(self.path, self.mode)
        self._worker = asyncio.create_task(self._work(), name="control-worker")
        log.info("control socket listening at %s (mode %04o)", self.path, self.mode)

    async def close(self) -> None:
        if self._server is not None:
            self._server.close()
        for task in [*self._conns, self._worker]:
            if task is not None:
                task.cancel()
        for task in [*self._conns, self._worker]:
            if task is not None:
                with contextlib.suppress(asyncio.CancelledError, Exception):
                    await task
        if self._server is not None:
            with contextlib.suppress(Exception):
                await asyncio.wait_for(self._server.wait_closed(), 1.0)
        with contextlib.suppress(FileNotFoundError):
            self.path.unlink()
        self._server = None

    async def serve(self) -> None:
        """Start, serve until cancelled, then close (a TaskGroup task)."""
        await self.start()
        try:
            await asyncio.Event().wait()
        finally:
            await self.close()

    # ------------------------------------------------------------------ requests

    def _parse(self, line: bytes) -> tuple[dict[str, Any] | None, dict[str, Any] | None]:
        """(request, None) or (None, error response)."""
        try:
            req = json.loads(line)
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            return None, {"ok": False, "error": f"bad JSON: {exc}"}
        if not isinstance(req, dict):
            return None, {"ok": False, "error": f"expected a JSON object, got {type(req).__name__}"}
        cmd = req.get("cmd")
        if not isinstance(cmd, str):
            return None, self._with_id(req, {"ok": False, "error": "missing 'cmd' (a string)"})
        if cmd not in self.commands:
            known = ", ".join(sorted(c for c in self.commands if not c.startswith("_")))
            return None, self._with_id(
                req, {"ok": False, "error": f"unknown command {cmd!r}; known: {known}"}
            )
        return req, None

    @staticmethod
    def _with_id(req: dict[str, Any], resp: dict[str, Any]) -> dict[str, Any]:
        if "id" in req:
            resp["id"] = req["id"]
        return resp

    async def _execute(self, req: dict[str, Any]) -> dict[str, Any]:
        cmd = req["cmd"]
        try:
            result = await _call(self.commands[cmd], req)
            resp: dict[str, Any] = {"ok": True, "result": result}
        except FalconrydError as exc:
            self.errors += 1
            resp = {"ok": False, "error": str(exc)}
        except Exception as exc:  # a handler bug must not take the socket down
            self.errors += 1
            log.exception("control command %r failed", cmd)
            resp = {"ok": False, "error": f"internal error in {cmd!r}: {exc!r}"}
        self.served += 1
        return self._with_id(req, resp)

    async def _work(self) -> None:
        while True:
            req, fut = await self._queue.get()
            if fut.cancelled():
                continue
            resp = await self._execute(req)
            if not fut.done():
                fut.set_result(resp)

    def _submit(self, line: bytes) -> asyncio.Future[dict[str, Any]]:
        loop = asyncio.get_running_loop()
        fut: asyncio.Future[dict[str, Any]] = loop.create_future()
        req, err = self._parse(line)
        if err is not None:
            self.errors += 1
            fut.set_result(err)
        elif req["cmd"] in self.urgent:
            # Run now, not behind the queue; a task so a slow handler cannot block reading.
            task = asyncio.ensure_future(self._execute(req))
            task.add_done_callback(
                lambda t: fut.set_result(t.result()) if not t.cancelled() else None
            )
        else:
            self._queue.put_nowait((req, fut))
        return fut

    async def _client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        task = asyncio.current_task()
        if task is not None:
            self._conns.add(task)
        pending: asyncio.Queue[asyncio.Future[dict[str, Any]] | None] = asyncio.Queue()

        async def write_responses() -> None:
            while (fut := await pending.get()) is not None:
                resp = await fut
                writer.write(json.dumps(resp, default=_json_default).encode() + b"\n")
                await writer.drain()

        sender = asyncio.create_task(write_responses())
        try:
            while True:
                try:
                    line = await reader.readline()
                except (ValueError, asyncio.LimitOverrunError):
                    err = {"ok": False, "error": f"request longer than {MAX_LINE} bytes"}
                    writer.write(json.dumps(err).encode() + b"\n")
                    break  # framing is lost: close this connection (the daemon carries on)
                if not line:
                    break
                if not line.strip():
                    continue
                pending.put_nowait(self._submit(line))
            pending.put_nowait(None)
            await sender
        except (ConnectionError, asyncio.CancelledError):
            pass
        finally:
            sender.cancel()
            with contextlib.suppress(Exception):
                writer.close()
            if task is not None:
                self._conns.discard(task)


def _json_default(obj: Any) -> Any:
    """JSON for what handlers commonly return: numpy arrays and scalars, enums, tuples."""
    if hasattr(obj, "tolist"):
        return obj.tolist()
    if hasattr(obj, "value"):
        return obj.value
    if isinstance(obj, (set, frozenset)):
        return sorted(obj)
    return repr(obj)


# ---------------------------------------------------------------------- client


def not_running_message(path: str | Path, why: str) -> str:
    return f"falconryd is not running (no daemon at {path}: {why})"


def request(path: str | Path, cmd: str, *, timeout_s: float = 5.0, **args: Any) -> dict[str, Any]:
    """Send one command and return the daemon's response; ControlError with one clear line."""
    msg = {"cmd": cmd, **args}
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    sock.settimeout(timeout_s)
    try:
        try:
            sock.connect(str(path))
        except (FileNotFoundError, ConnectionRefusedError) as exc:
            raise ControlError(not_running_message(path, exc.strerror or str(exc))) from None
        except PermissionError:
            raise ControlError(
                f"cannot reach falconryd at {path}: permission denied "
                "(join the socket's group, or use sudo)"
            ) from None
        except OSError as exc:
            raise ControlError(f"cannot reach falconryd at {path}: {exc}") from None
        try:
            sock.sendall(json.dumps(msg).encode() + b"\n")
            buf = b""
            while not buf.endswith(b"\n"):
                chunk = sock.recv(65536)
                if not chunk:
                    raise ControlError(f"falconryd at {path} closed the connection without answer")
                buf += chunk
        except TimeoutError:
            raise ControlError(
                f"falconryd at {path} did not answer within {timeout_s:g} s"
            ) from None
        except OSError as exc:
            raise ControlError(f"falconryd at {path}: {exc}") from None
    finally:
        sock.close()
    try:
        resp = json.loads(buf)
    except json.JSONDecodeError as exc:
        raise ControlError(f"falconryd at {path} sent a bad response: {exc}") from None
    if not isinstance(resp, dict):
        raise ControlError(f"falconryd at {path} sent a bad response: {resp!r}")
    return resp


async def arequest(path: str | Path, cmd: str, *, timeout_s: float = 5.0, **args: Any) -> dict:
    """`request` for asyncio code (tests, tools)."""
    return await asyncio.to_thread(request, path, cmd, timeout_s=timeout_s, **args)
