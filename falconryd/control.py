"""The control socket: a unix-socket JSON-lines protocol, server and client.

One request line → one response line:

    → {"cmd": "status"}                 (optional "id", echoed back; other keys are arguments)
    ← {"ok": true, "result": {...}}
    ← {"ok": false, "error": "unknown command 'fly'; known: estop, land, ..."}

Bad JSON, a non-object, a missing or unknown command, a request nested too
deep or carrying a huge number: an error response, and the connection stays
open (a line longer than `MAX_LINE` loses the framing: error, then close).
Replies are strict JSON (a NaN becomes null).

Fairness (a flooding client must not starve anyone, least of all `estop`):

* urgent commands (`estop`, `land`) run the moment their line is read, ahead
  of anything queued or running;
* ordinary commands run one at a time across all clients, taken round-robin
  from per-connection queues of at most `MAX_QUEUED`; the worker yields to the
  loop after each, so mocap and radio never wait behind the socket;
* each connection has a token-bucket rate limit; over it, or with its queue
  full, a request gets an immediate error reply instead of a place in line;
* a connection whose replies are not read (write buffer over `MAX_WRITE_BUFFER`,
  or not drained within `WRITE_STALL_S`) is dropped.

Responses on one connection keep the order of its requests.
"""

from __future__ import annotations

import asyncio
import contextlib
import inspect
import json
import logging
import math
import os
import socket
import stat
import time
from collections import deque
from collections.abc import Awaitable, Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from falconryd.errors import FalconrydError

log = logging.getLogger("falconryd.control")

MAX_LINE = 64 * 1024  # bytes of one request line
MAX_BRACKETS = 64  # '[' + '{' in one request: a control request is a flat object
MAX_DEPTH = 8  # nesting of the parsed request
MAX_NUMBER_CHARS = 40  # a number literal longer than this is refused (no 5,000-digit ints)
MAX_QUEUED = 16  # ordinary requests of one connection waiting for the worker
MAX_PENDING = 64  # unanswered requests of one connection (then it is read no further)
MAX_WRITE_BUFFER = 256 * 1024  # unread reply bytes: a client this far behind is dropped
WRITE_STALL_S = 2.0  # a reply buffer not drained for this long: the client is dropped
MAX_CLIENTS = 512  # concurrent connections (200 must be served; beyond: error and close)
BACKLOG = 512  # listen(2) backlog: 200 clients connecting at once never see EAGAIN
YIELD_EVERY = 16  # lines read from one connection before yielding to the loop
Handler = Callable[[dict[str, Any]], Awaitable[Any] | Any]


class ControlError(FalconrydError):
    """The control socket cannot be served or reached, or a command was refused."""


class CommandError(ControlError):
    """A handler refuses a request; the message goes back to the client as the error."""


class _BadRequest(ValueError):
    """A request line the parser refuses; the message goes back to the client."""


@dataclass(frozen=True)
class RateLimit:
    """Token bucket: `burst` requests at once, refilled at `per_s`."""

    per_s: float
    burst: float


ORDINARY_LIMIT = RateLimit(per_s=50.0, burst=100.0)  # status --watch is 1/s; tests poll 10/s
URGENT_LIMIT = RateLimit(per_s=20.0, burst=40.0)  # estop/land: generous, but no radio flood


class TokenBucket:
    """Sans-IO token bucket: `take(now)` is True when a request may go ahead."""

    def __init__(self, limit: RateLimit, now: float) -> None:
        self.limit = limit
        self.tokens = limit.burst
        self.stamp = now

    def take(self, now: float) -> bool:
        self.tokens = min(
            self.limit.burst, self.tokens + max(0.0, now - self.stamp) * self.limit.per_s
        )
        self.stamp = now
        if self.tokens >= 1.0:
            self.tokens -= 1.0
            return True
        return False


def _number(text: str) -> Any:
    if len(text) > MAX_NUMBER_CHARS:
        raise _BadRequest(f"number too long ({len(text)} characters, max {MAX_NUMBER_CHARS})")
    return text


def _int(text: str) -> int:
    return int(_number(text))


def _float(text: str) -> float:
    x = float(_number(text))
    if not math.isfinite(x):
        raise _BadRequest(f"number out of range: {text[:MAX_NUMBER_CHARS]}")
    return x


def _constant(name: str) -> Any:
    raise _BadRequest(f"{name} is not JSON")


def _depth(obj: Any, limit: int) -> int:
    """Nesting depth of a parsed request, counting no further than `limit` + 1."""
    if limit < 0 or not isinstance(obj, (dict, list)):
        return 0
    children = obj.values() if isinstance(obj, dict) else obj
    return 1 + max((_depth(c, limit - 1) for c in children), default=0)


_DECODER = json.JSONDecoder(parse_int=_int, parse_float=_float, parse_constant=_constant)


def parse_request(line: bytes) -> dict[str, Any]:
    """One request line → the request object; `_BadRequest` (one line, short) if refused.

    Pure and bounded: nesting is capped before the decoder recurses, numbers
    are capped before `int()` sees them, NaN/Infinity are refused.
    """
    if line.count(b"[") + line.count(b"{") > MAX_BRACKETS:
        raise _BadRequest(f"request nests too deep (more than {MAX_BRACKETS} brackets)")
    try:
        text = line.decode("utf-8")
        req = _DECODER.decode(text.strip())
    except UnicodeDecodeError as exc:
        raise _BadRequest(f"bad JSON: not UTF-8 ({exc.reason})") from None
    except json.JSONDecodeError as exc:
        raise _BadRequest(f"bad JSON: {exc.msg} at column {exc.colno}") from None
    except RecursionError:  # unreachable with MAX_BRACKETS, kept as a last guard
        raise _BadRequest("request nests too deep") from None
    except ValueError as exc:  # int() digit limit, or ours
        raise _BadRequest(str(exc)[:120]) from None
    if not isinstance(req, dict):
        raise _BadRequest(f"expected a JSON object, got {type(req).__name__}")
    if _depth(req, MAX_DEPTH) > MAX_DEPTH:
        raise _BadRequest(f"request nests too deep (max depth {MAX_DEPTH})")
    return req


def _finite(obj: Any) -> Any:
    """`obj` with every non-finite float replaced by None (strict JSON has no NaN)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    if hasattr(obj, "tolist"):  # numpy
        return _finite(obj.tolist())
    return obj


def encode_response(resp: dict[str, Any]) -> bytes:
    """One strict-JSON reply line; never raises (an unencodable reply becomes an error)."""
    try:
        text = json.dumps(resp, default=_json_default, allow_nan=False)
    except ValueError:
        try:
            text = json.dumps(_finite(resp), default=_json_default, allow_nan=False)
        except Exception as exc:  # a handler's odd result must not escape unreplied
            text = _unencodable(resp, exc)
    except Exception as exc:
        text = _unencodable(resp, exc)
    return text.encode() + b"\n"


def _unencodable(resp: dict[str, Any], exc: BaseException) -> str:
    why = f"{type(exc).__name__}: {exc}"[:200]
    log.error("control reply could not be encoded: %s", why)
    out: dict[str, Any] = {"ok": False, "error": f"internal error: reply not encodable ({why})"}
    ident = resp.get("id")
    if isinstance(ident, (str, int)) and not isinstance(ident, bool):
        out["id"] = ident
    return json.dumps(out)


async def _call(handler: Handler, request: dict[str, Any]) -> Any:
    result = handler(request)
    if inspect.isawaitable(result):
        result = await result
    return result


class _Conn:
    """One client connection's state: its queue, replies in order, its rate limits."""

    def __init__(self, writer: asyncio.StreamWriter, now: float) -> None:
        self.writer = writer
        self.work: deque[tuple[dict[str, Any], asyncio.Future[dict[str, Any]]]] = deque()
        self.pending: asyncio.Queue[asyncio.Future[dict[str, Any]] | None] = asyncio.Queue(
            MAX_PENDING
        )
        self.ordinary = TokenBucket(ORDINARY_LIMIT, now)
        self.urgent = TokenBucket(URGENT_LIMIT, now)
        self.closed = False
        self.limited = 0


class ControlServer:
    """Serves `commands` (name → handler(request) → JSON-able result) on a unix socket."""

    def __init__(
        self,
        path: str | Path,
        commands: Mapping[str, Handler],
        *,
        mode: int = 0o660,
        urgent: frozenset[str] = frozenset({"estop", "land"}),
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.path = Path(path)
        self.commands = dict(commands)
        self.mode = mode
        self.urgent = urgent
        self.clock = clock
        self.served = 0
        self.errors = 0
        self.rate_limited = 0
        self.dropped = 0
        self._ring: deque[_Conn] = deque()  # connections with queued ordinary work
        self._wake = asyncio.Event()
        self._server: asyncio.AbstractServer | None = None
        self._worker: asyncio.Task[None] | None = None
        self._conns: set[asyncio.Task[Any]] = set()
        self._urgent_tasks: set[asyncio.Task[Any]] = set()

    def stats(self) -> dict[str, int]:
        return {
            "clients": len(self._conns),
            "served": self.served,
            "errors": self.errors,
            "rate_limited": self.rate_limited,
            "dropped_clients": self.dropped,
        }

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
                self._client, path=str(self.path), limit=MAX_LINE, backlog=BACKLOG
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
        tasks = [*self._conns, *self._urgent_tasks, self._worker]
        for task in tasks:
            if task is not None:
                task.cancel()
        for task in tasks:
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

    def _check(self, line: bytes) -> tuple[dict[str, Any] | None, dict[str, Any] | None]:
        """(request, None) or (None, error response)."""
        try:
            req = parse_request(line)
        except _BadRequest as exc:
            return None, {"ok": False, "error": str(exc)}
        cmd = req.get("cmd")
        if not isinstance(cmd, str):
            return None, self._with_id(req, {"ok": False, "error": "missing 'cmd' (a string)"})
        if cmd not in self.commands:
            known = ", ".join(sorted(c for c in self.commands if not c.startswith("_")))
            return None, self._with_id(
                req, {"ok": False, "error": f"unknown command {cmd[:40]!r}; known: {known}"}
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
        """The one worker for ordinary commands: round-robin over connections."""
        while True:
            while not self._ring:
                self._wake.clear()
                await self._wake.wait()
            conn = self._ring.popleft()
            if conn.closed or not conn.work:
                continue
            req, fut = conn.work.popleft()
            if conn.work:
                self._ring.append(conn)
            if fut.done():
                continue
            resp = await self._execute(req)
            if not fut.done():
                fut.set_result(resp)
            await asyncio.sleep(0)  # a sync handler never yields: let mocap and radio run

    def _refuse(self, req: dict[str, Any], why: str) -> asyncio.Future[dict[str, Any]]:
        fut: asyncio.Future[dict[str, Any]] = asyncio.get_running_loop().create_future()
        fut.set_result(self._with_id(req, {"ok": False, "error": why}))
        return fut

    def _submit(self, conn: _Conn, line: bytes) -> asyncio.Future[dict[str, Any]]:
        loop = asyncio.get_running_loop()
        fut: asyncio.Future[dict[str, Any]] = loop.create_future()
        req, err = self._check(line)
        if err is not None:
            self.errors += 1
            fut.set_result(err)
            return fut
        assert req is not None
        now = self.clock()
        if req["cmd"] in self.urgent:
            if not conn.urgent.take(now):
                self.rate_limited += 1
                return self._refuse(
                    req, f"rate limited: over {URGENT_LIMIT.per_s:g} {req['cmd']}/s"
                )
            # Run now, not behind the queue; a task so a slow handler cannot block reading.
            task = asyncio.ensure_future(self._execute(req))
            self._urgent_tasks.add(task)

            def done(t: asyncio.Task[dict[str, Any]]) -> None:
                self._urgent_tasks.discard(t)
                if not t.cancelled() and not fut.done():
                    fut.set_result(t.result())

            task.add_done_callback(done)
            return fut
        if not conn.ordinary.take(now):
            self.rate_limited += 1
            conn.limited += 1
            return self._refuse(
                req, f"rate limited: over {ORDINARY_LIMIT.per_s:g} requests/s on this connection"
            )
        if len(conn.work) >= MAX_QUEUED:
            self.rate_limited += 1
            return self._refuse(req, f"busy: {MAX_QUEUED} requests of this connection queued")
        conn.work.append((req, fut))
        if len(conn.work) == 1:
            self._ring.append(conn)
            self._wake.set()
        return fut

    async def _send(self, conn: _Conn) -> None:
        """Write replies in request order; drop a client that does not read them."""
        writer = conn.writer
        while (fut := await conn.pending.get()) is not None:
            resp = await fut
            writer.write(encode_response(resp))
            buffered = writer.transport.get_write_buffer_size()
            if buffered > MAX_WRITE_BUFFER:
                raise _Drop(f"{buffered} reply bytes unread")
            try:
                # asyncio.timeout, not wait_for: 3.11's wait_for can swallow a cancellation.
                async with asyncio.timeout(WRITE_STALL_S):
                    await writer.drain()
            except TimeoutError:
                raise _Drop(f"replies not read for {WRITE_STALL_S:g} s") from None

    async def _read(self, conn: _Conn, reader: asyncio.StreamReader) -> None:
        lines = 0
        while True:
            try:
                line = await reader.readline()
            except (ValueError, asyncio.LimitOverrunError):
                await conn.pending.put(self._refuse({}, f"request longer than {MAX_LINE} bytes"))
                return  # framing is lost: close this connection (the daemon carries on)
            if not line:
                return
            lines += 1
            if lines % YIELD_EVERY == 0:
                await asyncio.sleep(0)  # a buffered flood is read in slices
            if not line.strip():
                continue
            await conn.pending.put(self._submit(conn, line))  # waits when MAX_PENDING unanswered

    async def _client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        task = asyncio.current_task()
        if len(self._conns) >= MAX_CLIENTS:
            with contextlib.suppress(Exception):
                writer.write(encode_response({"ok": False, "error": "too many clients"}))
                writer.close()
            return
        if task is not None:
            self._conns.add(task)
        conn = _Conn(writer, self.clock())
        rd = asyncio.create_task(self._read(conn, reader))
        sd = asyncio.create_task(self._send(conn))
        try:
            await asyncio.wait({rd, sd}, return_when=asyncio.FIRST_COMPLETED)
            if sd.done():
                sd.result()  # a drop or a reset: it cannot end normally before the reader
            else:
                rd.result()
                await conn.pending.put(None)
                await sd
        except _Drop as exc:
            self.dropped += 1
            log.warning("control: dropped a client: %s", exc)
        except (ConnectionError, asyncio.CancelledError):
            pass
        except Exception:  # a bug here must cost one connection, never the server
            log.exception("control: client connection failed")
        finally:
            conn.closed = True
            for _req, fut in conn.work:
                fut.cancel()
            conn.work.clear()
            for t in (rd, sd):
                t.cancel()
            for t in (rd, sd):
                with contextlib.suppress(asyncio.CancelledError, Exception):
                    await t
            with contextlib.suppress(Exception):
                writer.transport.abort()
            if task is not None:
                self._conns.discard(task)


class _Drop(Exception):
    """A client is dropped (not reading its replies)."""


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


async def arequest(
    path: str | Path, cmd: str, *, timeout_s: float = 5.0, **args: Any
) -> dict[str, Any]:
    """`request` for asyncio code (tests, tools)."""
    return await asyncio.to_thread(request, path, cmd, timeout_s=timeout_s, **args)
