"""Property-based fuzzing of what reads untrusted input: the dataset reader, the config loaders, the clamp.

Each property: a random corruption or value gives either the right result or the module's own clear error,
never another exception and never different data read as good. ``make test`` runs a fixed, bounded set of
examples (the ``ci`` profile, derandomised so the suite gives the same verdict on every run); ``make
test-all`` runs the ``thorough`` profile (``HYPOTHESIS_PROFILE=thorough``).
"""

from __future__ import annotations

import itertools
import json
import os
import socket
import tempfile
from pathlib import Path

import h5py
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from visuomotor.data.episodes import UNIT_DTYPE, DatasetError, Episode, EpisodeDataset, EpisodeWriter
from visuomotor.envs import COMPOUND_PUSH_GRAPH, ENV_ID
from visuomotor.envs.task_graph import UnitSegment
from visuomotor.robot import UnsafeCommandError, clamp_command

settings.register_profile(
    "ci", max_examples=30, derandomize=True, deadline=None, suppress_health_check=[HealthCheck.too_slow]
)
settings.register_profile("thorough", max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))


def _episode(t: int, seed: int) -> Episode:
    rng = np.random.default_rng(seed)
    return Episode(
        images=rng.integers(0, 255, (t, 8, 8, 3), dtype=np.uint8),
        joints=rng.normal(size=(t, 5)).astype(np.float32),
        actions=rng.normal(size=(t, 5)).astype(np.float32),
        states=rng.normal(size=(t, 12)),
        seed=seed,
        reset_options={"condition": "trained"},
        units=[UnitSegment("approach", "HOME", "READY", 0, 2), UnitSegment("push", "READY", "READY", 2, t)],
    )


EPISODES = [_episode(6, 0), _episode(7, 1)]


class GoodFile(bytes):
    """The bytes of a valid two-demo file (a short repr, so a failing example prints readably)."""

    def __repr__(self) -> str:
        return f"<good episode file, {len(self)} bytes>"


@pytest.fixture(scope="module")
def good_file(tmp_path_factory: pytest.TempPathFactory) -> bytes:
    path = tmp_path_factory.mktemp("fuzz") / "good.h5"
    with EpisodeWriter(path, ENV_ID, {"image_size": 8}, 10.0, COMPOUND_PUSH_GRAPH) as w:
        for ep in EPISODES:
            w.append(ep)
    return GoodFile(path.read_bytes())


def _chunk_spans(raw: bytes) -> list[tuple[int, int]]:
    """Byte ranges of every stored chunk of every dataset (where the data, not the metadata, lies)."""
    with tempfile.NamedTemporaryFile(suffix=".h5") as f:
        f.write(raw)
        f.flush()
        spans: list[tuple[int, int]] = []
        with h5py.File(f.name, "r") as h:

            def visit(_name: str, obj: object) -> None:
                if isinstance(obj, h5py.Dataset) and obj.chunks is not None:
                    for i in range(obj.id.get_num_chunks()):
                        info = obj.id.get_chunk_info(i)
                        spans.append((info.byte_offset, info.size))

            h.visititems(visit)
    return spans


def _read_all(path: Path) -> list[Episode]:
    with EpisodeDataset(path) as ds:
        return list(ds)


def _same_as_written(episodes: list[Episode]) -> None:
    assert len(episodes) == len(EPISODES)
    for ep, ref in zip(episodes, EPISODES, strict=True):
        for name in ("images", "joints", "actions", "states"):
            assert np.array_equal(getattr(ep, name), getattr(ref, name)), f"{name} read back changed"
        assert ep.units == ref.units


@given(data=st.data())
def test_corrupted_data_bytes_are_an_error_never_different_data(good_file: bytes, data: st.DataObject) -> None:
    spans = _chunk_spans(good_file)
    raw = bytearray(good_file)
    for _ in range(data.draw(st.integers(1, 4), label="corruptions")):
        offset, size = data.draw(st.sampled_from(spans), label="chunk")
        at = offset + data.draw(st.integers(0, size - 1), label="byte")
        raw[at] = data.draw(st.integers(0, 255).filter(lambda b, at=at: b != raw[at]), label="value")
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "bad.h5"
        path.write_bytes(bytes(raw))
        with pytest.raises(DatasetError, match="checksum failed"):
            _read_all(path)


@given(data=st.data())
def test_a_truncated_file_is_an_error(good_file: bytes, data: st.DataObject) -> None:
    cut = data.draw(st.integers(0, len(good_file) - 1), label="length kept")
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "cut.h5"
        path.write_bytes(good_file[:cut])
        with pytest.raises(DatasetError):
            _read_all(path)


UNIT_NAMES = [*COMPOUND_PUSH_GRAPH.unit_names, "fly", ""]
STATE_NAMES = [*COMPOUND_PUSH_GRAPH.states, "NOWHERE", ""]


@given(
    rows=st.lists(
        st.tuples(
            st.sampled_from(UNIT_NAMES),
            st.sampled_from(STATE_NAMES),
            st.sampled_from(STATE_NAMES),
            st.integers(-2, 9),
            st.integers(-2, 9),
        ),
        min_size=0,
        max_size=4,
    )
)
def test_random_unit_labels_load_only_when_they_tile_and_follow_the_graph(good_file: bytes, rows: list) -> None:
    units = [UnitSegment(*r) for r in rows]
    t = EPISODES[1].num_samples
    valid = bool(units) and all(
        u.name in COMPOUND_PUSH_GRAPH.unit_names
        and (u.from_state, u.to_state)
        == (COMPOUND_PUSH_GRAPH.unit(u.name).from_state, COMPOUND_PUSH_GRAPH.unit(u.name).to_state)
        for u in units
    )
    valid = valid and units[0].from_state == COMPOUND_PUSH_GRAPH.start_state
    valid = valid and units[0].t_start == 0 and units[-1].t_end == t
    valid = valid and all(a.t_end == b.t_start and a.to_state == b.from_state for a, b in itertools.pairwise(units))
    valid = valid and all(u.t_start < u.t_end for u in units)
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "units.h5"
        path.write_bytes(good_file)
        with h5py.File(path, "a") as f:
            del f["data/demo_1/units"]
            table = np.array([(n.encode(), a.encode(), b.encode(), s, e) for n, a, b, s, e in rows], dtype=UNIT_DTYPE)
            f["data/demo_1"].create_dataset("units", data=table)
        if valid:
            assert _read_all(path)[1].units == units
        else:
            with pytest.raises(DatasetError, match=r"\[demo_1\]"):
                _read_all(path)


ATTRS = {
    "data": ["format_version", "total", "fps", "env_kwargs", "task_graph"],
    "data/demo_0": ["num_samples", "seed", "reset_options"],
}
JUNK = st.one_of(
    st.integers(-(2**40), 2**40),
    st.floats(allow_nan=True, allow_infinity=True, allow_subnormal=False),
    st.text(st.characters(exclude_characters="\x00", exclude_categories=["Cs"]), max_size=20),  # what HDF5 can store
    st.just("{}"),
    st.just("[1, 2"),
)


@given(group=st.sampled_from(sorted(ATTRS)), data=st.data())
def test_random_metadata_is_an_error_or_reads_the_same_arrays(
    good_file: bytes, group: str, data: st.DataObject
) -> None:
    name = data.draw(st.sampled_from(ATTRS[group]), label="attribute")
    value = data.draw(JUNK, label="value")
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "meta.h5"
        path.write_bytes(good_file)
        with h5py.File(path, "a") as f:
            f[group].attrs[name] = value
        try:
            episodes = _read_all(path)
        except DatasetError:
            return
        _same_as_written(episodes)  # metadata that still parses must not change what is read


# ---------------------------------------------------------------------------------------- config loaders
CONFIG_VALUES = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(10**6), 10**6),
    st.floats(allow_nan=True, allow_infinity=True, allow_subnormal=False),
    st.text(max_size=8),
    st.lists(st.integers(0, 4), max_size=3),
    st.dictionaries(st.text(max_size=4), st.integers(), max_size=2),
)
SECTION = st.dictionaries(
    st.sampled_from(["epochs", "lam", "episodes", "demos_per_position", "model", "seed", "batch_size", "nonsense"]),
    CONFIG_VALUES,
    max_size=3,
)


@given(
    doc=st.one_of(
        st.dictionaries(
            st.sampled_from(["collect", "encoder", "policy", "evaluate", "extra"]),
            st.one_of(SECTION, CONFIG_VALUES),
            max_size=3,
        ),
        CONFIG_VALUES,
    )
)
def test_a_random_preset_file_is_refused_by_name_or_resolves_to_valid_configs(doc: object) -> None:
    from visuomotor.demo import DemoConfig

    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "preset.json"
        path.write_text(json.dumps(doc))
        try:
            config = DemoConfig(preset=str(path))
        except ValueError as exc:
            assert str(path) in str(exc) or "DemoConfig" in str(exc) or "must" in str(exc)
            return
        resolved = config.resolved(Path(d))  # every stage's typed config was built and checked
        assert resolved["encoder"]["epochs"] >= 1 and resolved["evaluate"]["episodes"] >= 1


@given(
    config=st.dictionaries(
        st.sampled_from(["feature_dim", "joint_dim", "hidden", "constraint", "lam", "states", "residual", "hiden"]),
        CONFIG_VALUES,
        max_size=6,
    )
)
def test_a_random_policy_configuration_is_a_checkpoint_error_or_a_valid_config(config: dict) -> None:
    from visuomotor.policies.attractor_lstm import AttractorLSTMConfig
    from visuomotor.training.checkpoint import CheckpointError, typed_config

    try:
        cfg = typed_config(AttractorLSTMConfig, config, "config.json")
    except CheckpointError as exc:
        assert str(exc).startswith("config.json: ")
        return
    assert cfg.hidden >= 1 and cfg.joint_dim >= 1 and cfg.lam >= 0


# ------------------------------------------------------------------------------------------------ clamp
# No subnormals: a PyTorch run in the same process may have set flush-to-zero (the encoders do).
FLOATS = st.floats(allow_nan=True, allow_infinity=True, width=64, allow_subnormal=False)


@given(
    n=st.integers(1, 7),
    data=st.data(),
    max_step=st.floats(1e-4, 1.0, allow_subnormal=False),
)
def test_the_clamp_sends_only_finite_bounded_commands(n: int, data: st.DataObject, max_step: float) -> None:
    lower = np.full(n, -2.0)
    upper = np.full(n, 2.0)
    targets = np.array(data.draw(st.lists(FLOATS, min_size=n, max_size=n), label="targets"))
    current = np.array(
        data.draw(
            st.lists(st.one_of(st.floats(-3, 3, allow_subnormal=False), FLOATS), min_size=n, max_size=n),
            label="current",
        )
    )
    try:
        safe, _ = clamp_command(targets, current, lower, upper, max_step)
    except UnsafeCommandError:
        assert not (np.isfinite(targets).all() and np.isfinite(current).all())
        return
    assert np.isfinite(safe).all()
    assert np.all(safe >= lower) and np.all(safe <= upper)
    # Within one step of the measured joints, unless a limit had to win (a joint measured outside it).
    inside = (current >= lower) & (current <= upper)
    assert np.all(np.abs(safe - current)[inside] <= max_step + 1e-12)


def _random_frame(rng: np.random.Generator) -> bytes:
    """One random message for the robot server: raw bytes, a framed random JSON document, or a
    request of the protocol with random (often hostile) values."""
    from test_robot_server import _frame

    kind = rng.integers(4)
    if kind == 0:
        return rng.bytes(int(rng.integers(0, 48)))
    values = [
        0,
        -1,
        1e300,
        -3e38,
        2**70,
        True,
        None,
        "x",
        [],
        {},
        [[[]]],
        float(rng.normal()),
        float(rng.normal() * 100),
    ]
    if kind == 1:
        doc = {str(rng.choice(["op", "targets", "nbytes", "episode", "mac"])): values[rng.integers(len(values))]}
        return _frame(json.dumps(doc).encode() if rng.random() < 0.8 else rng.bytes(int(rng.integers(1, 32))))
    op = str(rng.choice(["info", "observe", "command", "command", "command", "reset", "success", "stop", "nope"]))
    doc: dict = {"op": op}
    if op == "command":
        width = int(rng.choice([5, 5, 5, 4, 6, 0]))
        scale = float(rng.choice([0.01, 0.2, 3.0, 1e6]))
        targets: list = (rng.normal(size=width) * scale).tolist()
        if width and rng.random() < 0.2:
            targets[int(rng.integers(width))] = values[rng.integers(len(values))]
        doc["targets"] = targets
    if op == "reset":
        doc["episode"] = int(rng.integers(0, 3)) if rng.random() < 0.7 else values[rng.integers(len(values))]
    body = json.dumps(doc)
    if rng.random() < 0.05:
        body = body.replace("0.", "NaN, 0.", 1)  # Python's JSON extension, which no request may carry
    return _frame(body.encode())


def test_the_robot_server_survives_random_frames_and_never_passes_an_unbounded_command():
    """A live loopback server under random frames (``make test``: 300; ``make test-all``: 10,000): it
    never dies, and every command its robot receives lies within the limits and one step."""
    from test_robot_server import TOKEN, check_within_bounds, serve_in_thread
    from visuomotor.runtime.socket_robot import SocketRobot, _mac, recv_message, send_message

    frames = 10_000 if os.environ.get("HYPOTHESIS_PROFILE") == "thorough" else 300
    rng = np.random.default_rng(0)
    srv, robot, thread = serve_in_thread(client_timeout=0.5)
    assert srv.address is not None
    sock = None
    try:
        for _ in range(frames):
            if sock is None:
                sock = socket.create_connection(srv.address, timeout=5)
                hello, _ = recv_message(sock)
                if rng.random() < 0.9:  # mostly past the handshake, where the robot can be reached
                    send_message(sock, {"op": "auth", "mac": _mac(TOKEN, hello["challenge"])})
                    recv_message(sock)
            try:
                sock.sendall(_random_frame(rng))
                sock.settimeout(0.05)
                sock.recv(1 << 20)  # whatever came back (part of a reply, an error, or the close)
            except (TimeoutError, OSError):
                pass
            if rng.random() < 0.2:  # a fresh connection now and then, the old one left half-sent
                sock.close()
                sock = None
            assert thread.is_alive()
        check_within_bounds(robot)
        assert robot.received, "no random command reached the robot: the fuzzer tested only refusals"
        if sock is not None:
            sock.close()
        client = SocketRobot(port=srv.address[1], token=TOKEN)  # still serving, to a good client
        assert client.observe()["joints"].shape == (5,)
        client.close()
    finally:
        srv.shutdown()
        thread.join(10)
