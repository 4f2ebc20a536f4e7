"""A :class:`~visuomotor.robot.Robot` served from another process over TCP, and its client.

Protocol (version 1): every message is a 4-byte big-endian length, a UTF-8 JSON object of that
length, then ``nbytes`` raw bytes when the object has ``"nbytes"``. The client sends ``{"op": ...}``:

- ``info`` -> ``{"version", "control_period", "lower", "upper", "max_joint_step", "hooks"}``, and
  ``"command_space"`` (a :class:`~visuomotor.robot.CommandSpace`'s fields) when the robot declares one
- ``observe`` -> ``{"joints": [...], "shape": [H, W, 3], "nbytes": n}`` + the image bytes (uint8)
- ``command`` with ``"targets": [...]`` (the command in the robot's command space) -> ``{"sent": [...]}``
  (the server's robot clamps again)
- ``reset`` with ``"episode": i``, ``success``, ``stop`` -> ``{}``, ``{"success": bool}``, ``{}``

A failure on the server answers ``{"error": "..."}``; the client raises :class:`RobotConnectionError`
for it, for a closed connection and for a reply later than its ``timeout``, so the runner stops safely.
"""

from __future__ import annotations

import dataclasses
import json
import socket
import struct
import sys
import time
from typing import Any

import numpy as np

from visuomotor.robot import CommandSpace, Robot

PROTOCOL_VERSION = 1
_LENGTH = struct.Struct(">I")
_MAX_HEADER = 1 << 20


class RobotConnectionError(ConnectionError):
    """The robot server failed, went away or answered too late."""


def _recv_exact(sock: socket.socket, n: int) -> bytes:
    chunks, got = [], 0
    while got < n:
        chunk = sock.recv(min(n - got, 1 << 20))
        if not chunk:
            raise RobotConnectionError("the robot server closed the connection")
        chunks.append(chunk)
        got += len(chunk)
    return b"".join(chunks)


def send_message(sock: socket.socket, header: dict[str, Any], payload: bytes = b"") -> None:
    if payload:
        header = {**header, "nbytes": len(payload)}
    body = json.dumps(header).encode()
    sock.sendall(_LENGTH.pack(len(body)) + body + payload)


def recv_message(sock: socket.socket) -> tuple[dict[str, Any], bytes]:
    (length,) = _LENGTH.unpack(_recv_exact(sock, _LENGTH.size))
    if length > _MAX_HEADER:
        raise RobotConnectionError(f"a {length}-byte message header: not this protocol")
    header = json.loads(_recv_exact(sock, length))
    if not isinstance(header, dict):
        raise RobotConnectionError("a message that is not a JSON object: not this protocol")
    nbytes = int(header.get("nbytes", 0))
    return header, _recv_exact(sock, nbytes) if nbytes else b""


class SocketRobot:
    """The client: a :class:`~visuomotor.robot.Robot` whose every call is one request to the server.

    ``run --robot visuomotor.runtime.socket_robot:SocketRobot --robot-option port=5555``.
    """

    def __init__(
        self, host: str = "127.0.0.1", port: int = 5555, timeout: float = 2.0, connect_timeout: float = 10.0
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
        info, _ = self._call({"op": "info"})
        if info.get("version") != PROTOCOL_VERSION:
            raise RobotConnectionError(
                f"robot server speaks protocol {info.get('version')}, this client {PROTOCOL_VERSION}"
            )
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

    def _call(self, request: dict[str, Any]) -> tuple[dict[str, Any], bytes]:
        try:
            send_message(self._sock, request)
            reply, payload = recv_message(self._sock)
        except TimeoutError as exc:
            raise RobotConnectionError(
                f"the robot server at {self.address} did not answer {request['op']!r} in time"
            ) from exc
        except (OSError, ValueError) as exc:
            if isinstance(exc, RobotConnectionError):
                raise
            raise RobotConnectionError(f"the robot server at {self.address} failed: {exc}") from exc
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
        image = np.frombuffer(payload, np.uint8).reshape(reply["shape"]).copy()  # writable, as a camera frame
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
        self._sock.close()


def _handle(robot: Robot, request: dict[str, Any], realtime: bool, last: list[float]) -> tuple[dict[str, Any], bytes]:
    op = request.get("op")
    if op == "info":
        lower, upper = robot.joint_limits
        space = getattr(robot, "command_space", None)
        hooks = [h for h in ("reset", "success", "stop") if callable(getattr(robot, h, None))]
        return {
            "version": PROTOCOL_VERSION,
            "control_period": float(robot.control_period),
            "lower": np.asarray(lower, np.float64).tolist(),
            "upper": np.asarray(upper, np.float64).tolist(),
            "max_joint_step": float(robot.max_joint_step),
            "hooks": hooks,
            **({"command_space": dataclasses.asdict(space)} if space is not None else {}),
        }, b""
    if op == "observe":
        obs = robot.observe()
        image = np.ascontiguousarray(obs["image"], dtype=np.uint8)
        return {"joints": np.asarray(obs["joints"], np.float64).tolist(), "shape": list(image.shape)}, image.tobytes()
    if op == "command":
        if realtime:  # a real robot takes its period to carry a command out
            wait = last[0] + float(robot.control_period) - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            last[0] = time.monotonic()
        sent = robot.command(np.asarray(request["targets"], np.float64))
        return {"sent": np.asarray(sent, np.float64).tolist()}, b""
    if op in ("reset", "success", "stop"):
        hook = getattr(robot, op, None)
        if not callable(hook):
            return {} if op == "stop" else {"error": f"the robot has no {op} hook"}, b""
        value = hook(int(request.get("episode", 0))) if op == "reset" else hook()
        last[0] = time.monotonic()
        return ({"success": bool(value)} if op == "success" else {}), b""
    return {"error": f"unknown op {op!r}"}, b""


def serve_robot(
    robot: Robot, host: str = "127.0.0.1", port: int = 5555, realtime: bool = False, once: bool = False
) -> None:
    """Serve ``robot`` to one client at a time until killed (``once``: until the first client leaves).

    A request that fails on the robot is answered with ``{"error": ...}`` and the connection stays
    open; the client decides (the runner stops the robot)."""
    with socket.create_server((host, port)) as server:
        print(f"serving {type(robot).__name__} on {host}:{server.getsockname()[1]}", file=sys.stderr, flush=True)
        while True:
            conn, _ = server.accept()
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            last = [time.monotonic()]
            with conn:
                try:
                    while True:
                        request, _ = recv_message(conn)
                        try:
                            reply, payload = _handle(robot, request, realtime, last)
                        except Exception as exc:  # reported to the client, which stops the robot
                            reply, payload = {"error": f"{type(exc).__name__}: {exc}"}, b""
                        send_message(conn, reply, payload)
                except (RobotConnectionError, OSError):
                    pass  # the client left
            if once:
                return
