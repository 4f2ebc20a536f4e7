"""``serve-robot`` as a safety boundary: it clamps every command itself, asks for the token, survives
malformed, oversized, idle and concurrent clients, and holds and stops the robot on SIGTERM / SIGINT."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import struct
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from visuomotor.envs.sim_robot import SimRobot
from visuomotor.runtime.socket_robot import (
    PROTOCOL_VERSION,
    RobotConnectionError,
    RobotServer,
    SocketRobot,
    _mac,
    read_token,
    recv_message,
    send_message,
)

TOKEN = "0123456789abcdef" * 4


class LoggingSimRobot(SimRobot):
    """The simulated arm, keeping every command it received and whether ``stop()`` was called."""

    def __init__(self, **kw) -> None:
        super().__init__(**kw)
        self.received: list[tuple[np.ndarray, np.ndarray]] = []  # (measured joints before, command)
        self.stops = 0

    def command(self, targets: np.ndarray) -> np.ndarray:
        self.received.append((self.env.joints(), np.asarray(targets, np.float64)))
        return super().command(targets)

    def stop(self) -> None:
        self.stops += 1


def check_within_bounds(robot: LoggingSimRobot) -> None:
    """Every command the robot received lies within its limits and one step of its joints then."""
    lower, upper = robot.joint_limits
    for measured, cmd in robot.received:
        assert np.all(np.isfinite(cmd))
        assert np.all(cmd >= lower - 1e-9) and np.all(cmd <= upper + 1e-9)
        assert np.max(np.abs(cmd - measured)) <= robot.max_joint_step + 1e-6


def serve_in_thread(client_timeout: float = 2.0) -> tuple[RobotServer, LoggingSimRobot, threading.Thread]:
    """A server in a thread of its own, its robot made there (a renderer belongs to the thread that made it)."""
    made: list = []

    def run() -> None:
        robot = LoggingSimRobot()
        srv = RobotServer(robot, "127.0.0.1", 0, token=TOKEN, client_timeout=client_timeout)
        made.extend([srv, robot])
        try:
            srv.serve()
        finally:
            robot.close()

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 30
    while not made and time.monotonic() < deadline:
        time.sleep(0.01)
    srv, robot = made
    assert srv.ready.wait(30)
    return srv, robot, thread


@pytest.fixture
def server():
    srv, robot, thread = serve_in_thread()
    yield srv, robot
    srv.shutdown()
    thread.join(10)


def _raw(srv: RobotServer, auth: bool = True) -> socket.socket:
    """A connection past the greeting (and, with ``auth``, authenticated)."""
    assert srv.address is not None
    sock = socket.create_connection(srv.address, timeout=5)
    hello, _ = recv_message(sock)
    assert hello["version"] == PROTOCOL_VERSION and hello["auth"] == "hmac-sha256"
    if auth:
        send_message(sock, {"op": "auth", "mac": _mac(TOKEN, hello["challenge"])})
        assert recv_message(sock)[0] == {}
    return sock


def _frame(body: bytes) -> bytes:
    return struct.pack(">I", len(body)) + body


def test_every_command_is_clamped_on_the_server_and_a_non_finite_one_stops_the_robot(server):
    srv, robot = server
    sock = _raw(srv)
    # A hostile command far outside the limits (+-1 rad) and the 0.05 rad step, without observing first.
    send_message(sock, {"op": "command", "targets": [100, -100, 3e38, 0, 0]})
    reply, _ = recv_message(sock)
    assert reply["clamped"] is True
    check_within_bounds(robot)
    assert len(robot.received) == 1
    # 1e400 reads as inf: refused, the robot held once and stopped; commands refused until a reset.
    sock.sendall(_frame(b'{"op": "command", "targets": [1e400, 0, 0, 0, 0]}'))
    reply, _ = recv_message(sock)
    assert "refused" in reply["error"] and robot.stops == 1
    held = robot.received[-1]
    assert np.allclose(held[1], held[0], atol=1e-6)  # the hold: the measured joints
    send_message(sock, {"op": "command", "targets": [0, 0, 0, 0, 0]})
    assert "send reset" in recv_message(sock)[0]["error"]
    send_message(sock, {"op": "reset", "episode": 1})
    assert recv_message(sock)[0] == {}
    send_message(sock, {"op": "command", "targets": [0.5, 0.5, 0.5, 0.5, 0.5]})
    assert "sent" in recv_message(sock)[0]
    check_within_bounds(robot)
    sock.close()


def test_the_token_is_required_and_checked(server, tmp_path):
    srv, _ = server
    assert srv.address is not None
    with pytest.raises(RobotConnectionError, match="authentication failed"):
        SocketRobot(port=srv.address[1], token="not-the-token")
    with pytest.raises(RobotConnectionError, match="no robot token"):
        SocketRobot(port=srv.address[1], token_file=str(tmp_path / "missing"))
    sock = _raw(srv, auth=False)  # skipping the handshake
    send_message(sock, {"op": "info"})
    assert "authenticate first" in recv_message(sock)[0]["error"]
    robot = SocketRobot(port=srv.address[1], token=TOKEN)
    assert robot.joint_limits[0].shape == (5,)
    robot.close()
    # A server reachable from other machines never runs without the token.
    with pytest.raises(ValueError, match="needs the token"):
        RobotServer(SimRobot(), "0.0.0.0", 0, token=None)
    # The server makes a token file of its own, readable by its owner only, and a client finds it there.
    token, where = read_token(tmp_path / "new_token", create=True)
    assert len(token) == 64 and (Path(where).stat().st_mode & 0o077) == 0
    assert read_token(tmp_path / "new_token") == (token, where)


BAD_FRAMES = {
    "not JSON": _frame(b"{nope"),
    "bad UTF-8": _frame(b'{"op": "\xff\xfe"}'),
    "nbytes text": _frame(b'{"op": "observe", "nbytes": "abc"}'),
    "nbytes 1e400": _frame(b'{"op": "observe", "nbytes": 1e400}'),
    "a payload on a request": _frame(b'{"op": "observe", "nbytes": 4}') + b"abcd",
    "deeply nested": _frame(b'{"op": ' + b"[" * 20_000 + b"]" * 20_000 + b"}"),
    "NaN": _frame(b'{"op": "command", "targets": [NaN, 0, 0, 0, 0]}'),
    "a list": _frame(b"[1, 2]"),
    "oversized": struct.pack(">I", 1 << 30),
    "unknown op": _frame(b'{"op": "self_destruct"}'),
    "targets of text": _frame(b'{"op": "command", "targets": ["a", 0, 0, 0, 0]}'),
    "episode of text": _frame(b'{"op": "reset", "episode": "abc"}'),
}


@pytest.mark.parametrize("kind", sorted(BAD_FRAMES))
def test_a_malformed_message_is_answered_and_closed_and_the_server_goes_on(server, kind):
    srv, robot = server
    sock = _raw(srv)
    sock.sendall(BAD_FRAMES[kind])
    reply, _ = recv_message(sock)
    assert "error" in reply
    with contextlib.suppress(ConnectionResetError):  # closed with bytes of the bad message still unread
        assert sock.recv(1) == b""  # closed by the server
    sock.close()
    assert srv.address is not None
    client = SocketRobot(port=srv.address[1], token=TOKEN)  # the server still serves
    assert client.observe()["image"].shape == (64, 64, 3)
    client.close()
    check_within_bounds(robot)


def test_one_client_at_a_time_a_second_is_told_busy_and_an_idle_one_is_dropped(server):
    srv, robot = server
    assert srv.address is not None
    first = SocketRobot(port=srv.address[1], token=TOKEN)
    with pytest.raises(RobotConnectionError, match="busy"):
        SocketRobot(port=srv.address[1], token=TOKEN, connect_timeout=1)
    first.command(first.observe()["joints"])
    commands = len(robot.received)
    time.sleep(2.5)  # past the server's client timeout: the idle client is dropped, its robot held
    with pytest.raises(RobotConnectionError):
        first.observe()
    assert len(robot.received) == commands + 1  # the hold
    second = SocketRobot(port=srv.address[1], token=TOKEN)
    assert second.observe()["joints"].shape == (5,)
    second.close()


ROBOT_MODULE = textwrap.dedent(
    """
    import os
    from visuomotor.envs.sim_robot import SimRobot

    class Logged(SimRobot):
        def __init__(self, log, **kw):
            super().__init__(**kw)
            self.log = log
        def _write(self, what):
            with open(self.log, "a") as f:
                f.write(what + "\\n")
        def command(self, targets):
            self._write("command")
            return super().command(targets)
        def stop(self):
            self._write("stop")
        def close(self):
            self._write("close")
            super().close()
    """
)


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_holds_stops_and_closes_the_robot_and_exits_cleanly(tmp_path, sig):
    (tmp_path / "logged_robot.py").write_text(ROBOT_MODULE)
    log = tmp_path / "robot.log"
    env = {**os.environ, "PYTHONPATH": f"{tmp_path}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    cmd = [sys.executable, "-m", "visuomotor.cli", "serve-robot", "--port", "0", "--robot", "logged_robot:Logged"]
    proc = subprocess.Popen(
        [*cmd, "--robot-option", f"log={json.dumps(str(log))}"], stderr=subprocess.PIPE, text=True, env=env
    )
    try:
        assert proc.stderr is not None
        port = int(proc.stderr.readline().split(":")[-1].split()[0])
        client = SocketRobot(port=port)
        client.command(client.observe()["joints"])  # a client mid-episode
        proc.send_signal(sig)
        assert proc.wait(timeout=30) == 0
        err = proc.stderr.read()
    finally:
        proc.kill()
    assert "Traceback" not in err and f"{signal.Signals(sig).name} received" in err
    assert log.read_text().split() == ["command", "command", "stop", "close"]  # the hold, then stop, close


def test_insecure_is_refused_beyond_loopback():
    proc = subprocess.run(
        [sys.executable, "-m", "visuomotor.cli", "serve-robot", "--host", "0.0.0.0", "--insecure"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 2 and "loopback only" in proc.stderr and "Traceback" not in proc.stderr


def test_only_loopback_addresses_count_as_this_machine_only():
    from visuomotor.runtime.socket_robot import is_loopback

    assert is_loopback("127.0.0.1") and is_loopback("localhost") and is_loopback("127.0.0.2")
    assert not is_loopback("0.0.0.0") and not is_loopback("no-such-host.invalid")
