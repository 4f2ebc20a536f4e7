"""A :class:`~visuomotor.robot.Robot` served from another process over TCP, and its client.

Protocol (version 2): every message is a 4-byte big-endian length, a UTF-8 JSON object of that
length, then ``nbytes`` raw bytes when the object has ``"nbytes"`` (replies only: a request carries
none). On connecting, the server greets first: ``{"version": 2, "auth": "hmac-sha256", "challenge":
HEX}`` (or ``"auth": null`` for a server started with ``--insecure``), or ``{"error": "busy: ..."}``
when another client holds the robot. With ``auth`` the client's first request is ``{"op": "auth",
"mac": HEX}``, the HMAC-SHA256 of the challenge's bytes under the shared token; then ``{"op": ...}``:

- ``info`` -> ``{"version", "control_period", "lower", "upper", "max_joint_step", "hooks"}``, and
  ``"command_space"`` (a :class:`~visuomotor.robot.CommandSpace`'s fields) when the robot declares one
- ``observe`` -> ``{"joints": [...], "shape": [H, W, 3], "nbytes": n}`` + the image bytes (uint8)
- ``command`` with ``"targets": [...]`` (the command in the robot's command space) -> ``{"sent": [...],
  "clamped": bool}``: the server clamps every command itself (:func:`~visuomotor.robot.clamp_command`
  against the joints it measured last) before the robot sees it; a non-finite or wrong-width command is
  refused with a safe stop (hold, ``stop()``), and commands are refused until the next ``reset``
- ``reset`` with ``"episode": i``, ``success``, ``stop`` -> ``{}``, ``{"success": bool}``, ``{}``
- ``close`` -> ``{}``, and the server ends the connection (a client that leaves without it, or goes
  quiet past the server's ``client_timeout``, has its robot held where it is)

A failure of the robot answers ``{"error": "..."}`` and the connection stays open (the client decides:
the runner stops the robot). A malformed, oversized or deeply nested message answers ``{"error": ...}``
and closes that connection; the server goes on serving. The client raises
:class:`RobotConnectionError` for an error, a closed connection and a reply later than its ``timeout``,
so the runner stops safely. The token authenticates the client; it does not encrypt the connection.
"""

from __future__ import annotations

import dataclasses
import hashlib
import hmac
import ipaddress
import json
import os
import secrets
import selectors
import socket
import stat
import struct
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from visuomotor import jsonfile
from visuomotor.robot import CommandSpace, Robot, UnsafeCommandError, clamp_command, command_space_of
from visuomotor.runtime.robot_runner import check_robot, safe_stop, stop_signals

PROTOCOL_VERSION = 2
_LENGTH = struct.Struct(">I")
#: Largest reply header the client reads, and largest image payload (a 4K RGB frame is 25 MB).
MAX_REPLY_HEADER = 1 << 20
MAX_PAYLOAD = 256 << 20
#: Largest request the server reads: a command of a few dozen joints is a few hundred bytes.
MAX_REQUEST = 64 << 10
#: The shared secret itself, or the file holding it (else :func:`default_token_file`).
TOKEN_ENV = "VISUOMOTOR_ROBOT_TOKEN"
TOKEN_FILE_ENV = "VISUOMOTOR_ROBOT_TOKEN_FILE"


class RobotConnectionError(ConnectionError):
    """The robot server failed, went away, refused this client or answered too late."""


class ProtocolError(ValueError):
    """A message that is not this protocol's (malformed, oversized, nested too deeply)."""


def default_token_file() -> Path:
    """``$VISUOMOTOR_ROBOT_TOKEN_FILE``, else ``$XDG_CONFIG_HOME/visuomotor/robot_token`` (``~/.config``)."""
    if os.environ.get(TOKEN_FILE_ENV):
        return Path(os.environ[TOKEN_FILE_ENV])
    base = Path(os.environ.get("XDG_CONFIG_HOME") or Path.home() / ".config")
    return base / "visuomotor" / "robot_token"


def read_token(token_file: str | os.PathLike | None = None, create: bool = False) -> tuple[str, str]:
    """The shared token and where it came from: ``$VISUOMOTOR_ROBOT_TOKEN``, else the file
    (``token_file`` or :func:`default_token_file`). ``create``: a missing file is made with a new random
    token, readable by its owner only (what the server does, so that a client on the same machine
    finds it)."""
    if os.environ.get(TOKEN_ENV) and token_file is None:
        return os.environ[TOKEN_ENV].strip(), f"${TOKEN_ENV}"
    path = Path(token_file) if token_file is not None else default_token_file()
    if not path.exists() and create:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w") as f:
            f.write(secrets.token_hex(32) + "\n")
        os.replace(tmp, path)
    try:
        token = path.read_text().strip()
    except OSError as exc:
        raise RobotConnectionError(
            f"no robot token: {path} cannot be read ({exc.strerror or exc}); copy the server's token file "
            f"there, pass token_file=..., or set ${TOKEN_ENV}"
        ) from exc
    if not token:
        raise RobotConnectionError(f"the robot token file {path} is empty")
    if path.stat().st_mode & (stat.S_IRWXG | stat.S_IRWXO):
        print(f"warning: the robot token file {path} is readable by others (chmod 600 it)", file=sys.stderr)
    return token, str(path)


def is_loopback(host: str) -> bool:
    """Whether ``host`` names this machine's loopback interface only (``127.0.0.0/8``, ``::1``)."""
    try:
        infos = socket.getaddrinfo(host, None)
    except OSError:
        return False
    return bool(infos) and all(ipaddress.ip_address(info[4][0]).is_loopback for info in infos)


def _mac(token: str, challenge: str) -> str:
    return hmac.new(token.encode(), bytes.fromhex(challenge), hashlib.sha256).hexdigest()


def _recv_exact(sock: socket.socket, n: int) -> bytes:
    chunks, got = [], 0
    while got < n:
        chunk = sock.recv(min(n - got, 1 << 20))
        if not chunk:
            raise RobotConnectionError("the other side closed the connection")
        chunks.append(chunk)
        got += len(chunk)
    return b"".join(chunks)


def send_message(sock: socket.socket, header: dict[str, Any], payload: bytes = b"") -> None:
    if payload:
        header = {**header, "nbytes": len(payload)}
    body = json.dumps(header).encode()
    sock.sendall(_LENGTH.pack(len(body)) + body + payload)


def parse_header(body: bytes, max_payload: int = MAX_PAYLOAD) -> dict[str, Any]:
    """A message's JSON object; :class:`ProtocolError` for one that is not a JSON object (bad UTF-8,
    bad JSON, nested too deeply, NaN) or whose ``nbytes`` is not a whole number in ``[0, max_payload]``."""
    try:
        header = jsonfile.loads(body, "message", allow_constants=False)
    except ValueError as exc:
        raise ProtocolError(str(exc)) from exc
    if not isinstance(header, dict):
        raise ProtocolError("a message that is not a JSON object: not this protocol")
    nbytes = header.get("nbytes", 0)
    if isinstance(nbytes, bool) or not isinstance(nbytes, int) or not 0 <= nbytes <= max_payload:
        raise ProtocolError(f"nbytes {nbytes!r}: a whole number of bytes from 0 to {max_payload}")
    return header


def recv_message(
    sock: socket.socket, max_header: int = MAX_REPLY_HEADER, max_payload: int = MAX_PAYLOAD
) -> tuple[dict[str, Any], bytes]:
    """One message (blocking): its JSON object (:func:`parse_header`) and its payload; a header over
    ``max_header`` bytes is a :class:`ProtocolError`."""
    (length,) = _LENGTH.unpack(_recv_exact(sock, _LENGTH.size))
    if length > max_header:
        raise ProtocolError(f"a {length}-byte message header (at most {max_header}): not this protocol")
    header = parse_header(_recv_exact(sock, length), max_payload)
    nbytes = header.get("nbytes", 0)
    return header, _recv_exact(sock, nbytes) if nbytes else b""


class SocketRobot:
    """The client: a :class:`~visuomotor.robot.Robot` whose every call is one request to the server.

    ``run --robot visuomotor.runtime.socket_robot:SocketRobot --robot-option port=5555``; the token is
    ``token``, else ``$VISUOMOTOR_ROBOT_TOKEN``, else the file ``token_file`` (default
    :func:`default_token_file`, where a server on the same machine writes its own).
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = 5555,
        timeout: float = 2.0,
        connect_timeout: float = 10.0,
        token: str | None = None,
        token_file: str | None = None,
    ) -> None:
        deadline = time.monotonic() + connect_timeout
        while True:  # the server may still be starting
            try:
                self._sock = socket.create_connection((host, int(port)), timeout=timeout)
                break
            except OSError as exc:
                if time.monotonic() > deadline:
                    raise RobotConnectionError(f"no robot server at {host}:{port} ({exc})") from exc
                time.sleep(0.1)
        self._sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.address = (host, int(port))
        try:
            self._greet(token, token_file)
            info, _ = self._call({"op": "info"})
        except BaseException:
            self._sock.close()
            raise
        self._period = float(info["control_period"])
        self._limits = (np.asarray(info["lower"], np.float64), np.asarray(info["upper"], np.float64))
        self._max_step = float(info["max_joint_step"])
        self._hooks = set(info.get("hooks", []))
        space = info.get("command_space")
        if space is not None:  # the served robot's own; without one, joint targets
            fields: dict[str, Any] = {k: tuple(v) if isinstance(v, list) else v for k, v in space.items()}
            try:
                self.command_space = CommandSpace(**fields)
            except (TypeError, ValueError) as exc:
                raise RobotConnectionError(f"the robot server's command_space {space!r}: {exc}") from exc

    def _greet(self, token: str | None, token_file: str | None) -> None:
        hello, _ = self._reply("did not greet (a server of protocol 1?)")
        if "error" in hello:
            raise RobotConnectionError(f"robot server at {self.address}: {hello['error']}")
        if hello.get("version") != PROTOCOL_VERSION:
            raise RobotConnectionError(
                f"robot server speaks protocol {hello.get('version')}, this client {PROTOCOL_VERSION}"
            )
        if hello.get("auth") is None:
            return
        if hello.get("auth") != "hmac-sha256" or not isinstance(hello.get("challenge"), str):
            raise RobotConnectionError(f"robot server at {self.address}: unknown authentication {hello!r}")
        secret = token if token is not None else read_token(token_file)[0]
        try:
            self._call({"op": "auth", "mac": _mac(secret, hello["challenge"])})
        except RobotConnectionError as exc:
            raise RobotConnectionError(
                f"{exc} (the token is not the server's: copy its token file, or pass token=... / token_file=...)"
            ) from exc

    def _reply(self, late: str) -> tuple[dict[str, Any], bytes]:
        """The server's next message; a :class:`RobotConnectionError` saying ``late`` after the timeout."""
        try:
            return recv_message(self._sock)
        except TimeoutError as exc:
            raise RobotConnectionError(f"the robot server at {self.address} {late}") from exc
        except RobotConnectionError:
            raise
        except (OSError, ValueError) as exc:
            raise RobotConnectionError(f"the robot server at {self.address} failed: {exc}") from exc

    def _call(self, request: dict[str, Any]) -> tuple[dict[str, Any], bytes]:
        try:
            send_message(self._sock, request)
        except OSError as exc:
            raise RobotConnectionError(f"the robot server at {self.address} failed: {exc}") from exc
        reply, payload = self._reply(f"did not answer {request['op']!r} in time")
        if "error" in reply:
            raise RobotConnectionError(f"robot server: {reply['error']}")
        return reply, payload

    @property
    def control_period(self) -> float:
        return self._period

    @property
    def joint_limits(self) -> tuple[np.ndarray, np.ndarray]:
        return self._limits[0].copy(), self._limits[1].copy()

    @property
    def max_joint_step(self) -> float:
        return self._max_step

    def observe(self) -> dict[str, np.ndarray]:
        reply, payload = self._call({"op": "observe"})
        shape = reply.get("shape")
        if not isinstance(shape, list) or len(payload) != int(np.prod(shape)):
            raise RobotConnectionError(f"the robot server sent {len(payload)} image bytes for shape {shape!r}")
        image = np.frombuffer(payload, np.uint8).reshape(shape).copy()  # writable, as a camera frame
        return {"image": image, "joints": np.asarray(reply["joints"], np.float32)}

    def command(self, targets: np.ndarray) -> np.ndarray:
        reply, _ = self._call({"op": "command", "targets": np.asarray(targets, np.float64).tolist()})
        return np.asarray(reply["sent"], np.float64)

    def reset(self, episode: int) -> None:
        if "reset" not in self._hooks:
            raise RobotConnectionError("the served robot has no reset hook")
        self._call({"op": "reset", "episode": int(episode)})

    def success(self) -> bool | None:
        if "success" not in self._hooks:
            return None
        return bool(self._call({"op": "success"})[0]["success"])

    def stop(self) -> None:
        self._call({"op": "stop"})

    def close(self) -> None:
        try:
            self._call({"op": "close"})
        except RobotConnectionError:
            pass  # the server is gone already: nothing to tell it
        finally:
            self._sock.close()


def _number_list(request: dict[str, Any], key: str) -> np.ndarray:
    value = request.get(key)
    if (
        not isinstance(value, list)
        or len(value) > 256
        or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)
    ):
        raise ProtocolError(f"{key!r} must be a list of at most 256 numbers")
    try:
        return np.asarray(value, dtype=np.float64)
    except OverflowError as exc:  # an integer beyond float64
        raise ProtocolError(f"{key!r}: {exc}") from exc


@dataclasses.dataclass
class _Client:
    """One connection's state in the server's loop."""

    sock: socket.socket
    challenge: str
    authed: bool
    last: float
    buffer: bytearray = dataclasses.field(default_factory=bytearray)
    moved: bool = False  # commanded the robot since the last reset (held if it leaves without "close")


class RobotServer:
    """Serves one robot to one client at a time (see the module docstring for the protocol).

    One thread does everything: every call into the robot happens in the thread that made it (a
    renderer's or a driver's context belongs to its thread), and a stalled or flooding client only
    ever holds its own connection. ``token`` ``None`` serves without authentication (loopback only).
    :meth:`serve` returns the name of the signal that ended it (``None``: ``once`` and the client left,
    or :meth:`shutdown`)."""

    def __init__(
        self,
        robot: Robot,
        host: str = "127.0.0.1",
        port: int = 5555,
        token: str | None = None,
        realtime: bool = False,
        once: bool = False,
        client_timeout: float = 60.0,
        notes: list[str] | None = None,
    ) -> None:
        if token is None and not is_loopback(host):
            raise ValueError(f"serve-robot --host {host}: a server reachable from other machines needs the token")
        if not 0 < client_timeout < float("inf"):
            raise ValueError(f"serve-robot --client-timeout must be a positive number of seconds, got {client_timeout}")
        self.robot = check_robot(robot)
        self.host, self.port, self.token = host, int(port), token
        self.realtime, self.once, self.client_timeout = realtime, once, float(client_timeout)
        self.notes = list(notes or [])  # printed after the line naming the port
        lower, upper = (np.asarray(a, dtype=np.float64) for a in self.robot.joint_limits)
        self._lower, self._upper = lower, upper
        self._space = command_space_of(self.robot)
        self._bounds = self._space.step_bounds(len(lower), float(self.robot.max_joint_step))
        self._measured: np.ndarray | None = None  # the joints of the last observation
        self._fresh = False  # observed since the last command
        self._stopped: str | None = None  # a safe stop after an unsafe command: commands refused until reset
        self._last_command = time.monotonic()
        self._stop = threading.Event()
        self._client: _Client | None = None
        self.address: tuple[str, int] | None = None
        self.ready = threading.Event()

    def shutdown(self) -> None:
        """End :meth:`serve` from another thread (a signal does it in the serving thread)."""
        self._stop.set()

    def serve(self) -> str | None:
        with (
            socket.create_server((self.host, self.port)) as server,
            selectors.DefaultSelector() as selector,
            stop_signals() as caught,
        ):
            server.setblocking(False)
            selector.register(server, selectors.EVENT_READ)
            self.address = server.getsockname()[:2]
            auth = "token required" if self.token is not None else "no token (--insecure)"
            print(
                f"serving {type(self.robot).__name__} on {self.host}:{self.address[1]} ({auth})",
                file=sys.stderr,
                flush=True,
            )
            for note in self.notes:
                print(note, file=sys.stderr, flush=True)
            self.ready.set()
            served = False
            while not caught and not self._stop.is_set():
                if self.once and served and self._client is None:
                    return None
                for key, _ in selector.select(timeout=0.1):
                    if key.fileobj is server:
                        served = self._accept(server, selector) or served
                    elif self._client is not None:
                        self._read(selector)
                client = self._client
                if client is not None and time.monotonic() - client.last > self.client_timeout:
                    self._drop(selector, f"no request for {self.client_timeout:g} s: connection closed")
            if self._client is not None:
                self._drop(selector, "the server is stopping", hold=False)
            if caught:
                _held, error = safe_stop(self.robot, self._measured, observe=True)
                if error:
                    print(f"serve-robot: {error}", file=sys.stderr)
                return caught[0]
        return None

    def _accept(self, server: socket.socket, selector: selectors.BaseSelector) -> bool:
        try:
            conn, _peer = server.accept()
        except BlockingIOError:
            return False
        conn.settimeout(5.0)  # sends; a client that stops reading its replies is dropped
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        if self._client is not None and self._client_left():
            self._drop(selector, None)  # it closed before this one connected: not busy
        if self._client is not None:
            with conn:
                _send_quietly(conn, {"error": "busy: the robot is serving another client"})
            return False
        challenge = secrets.token_hex(32)
        auth = "hmac-sha256" if self.token is not None else None
        try:
            send_message(conn, {"version": PROTOCOL_VERSION, "auth": auth, "challenge": challenge})
        except OSError:
            conn.close()
            return False
        self._client = _Client(conn, challenge, authed=self.token is None, last=time.monotonic())
        selector.register(conn, selectors.EVENT_READ)
        return True

    def _client_left(self) -> bool:
        """Whether the current client has closed its end (its goodbye not read yet)."""
        assert self._client is not None
        sock = self._client.sock
        timeout = sock.gettimeout()
        sock.setblocking(False)  # a look, not a wait (a socket with a timeout would wait for data)
        try:
            return sock.recv(1, socket.MSG_PEEK) == b""
        except BlockingIOError:
            return False
        except OSError:
            return True
        finally:
            sock.settimeout(timeout)

    def _drop(self, selector: selectors.BaseSelector, why: str | None, hold: bool = True) -> None:
        """End the connection (answering ``why`` first); a client that commanded the robot and left
        without ``close`` has the robot held where it is."""
        client = self._client
        assert client is not None
        self._client = None
        selector.unregister(client.sock)
        if why is not None:
            _send_quietly(client.sock, {"error": why})
        client.sock.close()
        if hold and client.moved:
            try:
                q = np.asarray(self.robot.observe()["joints"], dtype=np.float64)
                self._move(self._space.hold(q))
            except Exception as exc:  # nothing more to do here; the next client finds out
                print(f"serve-robot: holding after the client left failed: {exc}", file=sys.stderr)

    def _read(self, selector: selectors.BaseSelector) -> None:
        client = self._client
        assert client is not None
        try:
            data = client.sock.recv(1 << 16)
        except (BlockingIOError, TimeoutError):
            return
        except OSError:
            data = b""
        if not data:  # the client left
            self._drop(selector, None)
            return
        client.buffer += data
        client.last = time.monotonic()
        try:
            while self._client is client and len(client.buffer) >= _LENGTH.size:
                (length,) = _LENGTH.unpack_from(client.buffer)
                if length > MAX_REQUEST:
                    raise ProtocolError(f"a {length}-byte request (at most {MAX_REQUEST}): not this protocol")
                if len(client.buffer) < _LENGTH.size + length:
                    return
                body = bytes(client.buffer[_LENGTH.size : _LENGTH.size + length])
                del client.buffer[: _LENGTH.size + length]
                request = parse_header(body, max_payload=0)
                self._request(selector, client, request)
        except ProtocolError as exc:
            if self._client is client:
                self._drop(selector, f"bad request: {exc}")
        except OSError:  # a reply could not be sent: the client is gone or stopped reading
            if self._client is client:
                self._drop(selector, None)

    def _request(self, selector: selectors.BaseSelector, client: _Client, request: dict[str, Any]) -> None:
        op = request.get("op")
        if not client.authed:
            mac = request.get("mac")
            if op != "auth" or not isinstance(mac, str):
                raise ProtocolError("authenticate first: {'op': 'auth', 'mac': ...}")
            assert self.token is not None
            if not hmac.compare_digest(mac.encode(), _mac(self.token, client.challenge).encode()):
                self._drop(selector, "authentication failed", hold=False)
                return
            client.authed = True
            send_message(client.sock, {})
            return
        if op == "close":
            send_message(client.sock, {})
            client.moved = False  # an orderly leave: the client stopped or finished its episode
            self._drop(selector, None)
            return
        try:
            reply, payload = self._handle(request)
        except ProtocolError:
            raise
        except Exception as exc:  # reported to the client, which stops the robot
            reply, payload = {"error": f"{type(exc).__name__}: {exc}"}, b""
        if op == "command":
            client.moved = True
        elif op == "reset":
            client.moved = False
        send_message(client.sock, reply, payload)

    def _handle(self, request: dict[str, Any]) -> tuple[dict[str, Any], bytes]:
        op = request.get("op")
        robot = self.robot
        if op == "info":
            space = getattr(robot, "command_space", None)
            hooks = [h for h in ("reset", "success", "stop") if callable(getattr(robot, h, None))]
            return {
                "version": PROTOCOL_VERSION,
                "control_period": float(robot.control_period),
                "lower": self._lower.tolist(),
                "upper": self._upper.tolist(),
                "max_joint_step": float(robot.max_joint_step),
                "hooks": hooks,
                **({"command_space": dataclasses.asdict(space)} if space is not None else {}),
            }, b""
        if op == "observe":
            obs = robot.observe()
            image = np.ascontiguousarray(obs["image"], dtype=np.uint8)
            self._measured = np.asarray(obs["joints"], np.float64)
            self._fresh = True
            return {"joints": self._measured.tolist(), "shape": list(image.shape)}, image.tobytes()
        if op == "command":
            return self._command(_number_list(request, "targets")), b""
        if op in ("reset", "success", "stop"):
            episode = request.get("episode", 0)
            if op == "reset" and (isinstance(episode, bool) or not isinstance(episode, int) or episode < 0):
                raise ProtocolError(f"reset's episode must be a whole number >= 0, got {episode!r}")
            hook = getattr(robot, op, None)
            if not callable(hook):
                return {} if op == "stop" else {"error": f"the robot has no {op} hook"}, b""
            value = hook(episode) if op == "reset" else hook()
            self._fresh = False  # a hook may move the arm: the next command is clamped from a new reading
            if op == "reset":
                self._stopped = None
            self._last_command = time.monotonic()
            return ({"success": bool(value)} if op == "success" else {}), b""
        raise ProtocolError(f"unknown op {op!r}")

    def _command(self, u: np.ndarray) -> dict[str, Any]:
        if self._stopped is not None:
            raise UnsafeCommandError(f"the robot was stopped ({self._stopped}); send reset before commanding it")
        if not self._fresh or self._measured is None:  # clamp against a measurement of now, not of before
            self._measured = np.asarray(self.robot.observe()["joints"], np.float64)
        measured = self._measured
        try:
            target = self._space.target(u, measured)
            safe, clamped = clamp_command(target, measured, self._lower, self._upper, self._bounds)
            command = self._space.command(safe, measured)
        except UnsafeCommandError as exc:
            self._stopped = str(exc)
            safe_stop(self.robot, measured, observe=True)
            raise UnsafeCommandError(f"{exc}; refused, and the robot was held and stopped") from exc
        if self.realtime:  # a real robot takes its period to carry a command out
            wait = self._last_command + float(self.robot.control_period) - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            self._last_command = time.monotonic()
        sent = self._move(command)
        return {"sent": np.asarray(sent, np.float64).tolist(), "clamped": clamped}

    def _move(self, command: np.ndarray) -> np.ndarray:
        """Command the robot; the arm moves, so the next command is clamped from a new reading."""
        self._fresh = False
        return np.asarray(self.robot.command(command))


def _send_quietly(conn: socket.socket, header: dict[str, Any]) -> None:
    try:
        conn.settimeout(1.0)
        send_message(conn, header)
    except OSError:
        pass


def serve_robot(
    robot: Robot,
    host: str = "127.0.0.1",
    port: int = 5555,
    realtime: bool = False,
    once: bool = False,
    token: str | None = None,
    client_timeout: float = 60.0,
) -> str | None:
    """Serve ``robot`` until a signal (SIGINT / SIGTERM: the robot is held and stopped) or, with
    ``once``, until the first client leaves; returns the signal's name (``None`` otherwise)."""
    return RobotServer(robot, host, port, token, realtime, once, client_timeout).serve()
