"""The policy server end to end: one real ``python -m falcon_jax.serve`` process per module on a
micro LSTM checkpoint (window 2, temporal ensembling: state across calls both ways), driven by
openpi's own ``WebsocketClientPolicy`` and by ``falcon_jax.serve.client``. Answers equal the
in-process ``FalconPolicy`` on the same checkpoint; 16 concurrent clients keep separate state; bad
inputs get named errors while the server keeps serving; disconnects and stalled clients leave no
trace; SIGTERM shuts down gracefully. Loopback only, every wait bounded."""

import asyncio
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.request

import jax
import jax.numpy as jnp
import msgpack
import numpy as np
import pytest
from model_helpers import micro_config, write_micro_checkpoint
from openpi_client import msgpack_numpy as openpi_msgpack
from openpi_client.websocket_client_policy import WebsocketClientPolicy
from test_policy import STATS  # the in-process policy tests' action statistics
from websockets.sync.client import connect

from falcon_jax.data.inputs import ModelInputs
from falcon_jax.models.vlm.tokenizer import WordTokenizer
from falcon_jax.policy import FalconPolicy
from falcon_jax.serve import wire
from falcon_jax.serve.batcher import (
    Batcher,
    PolicyEngine,
    Request,
    RequestError,
    ShuttingDown,
    buckets,
)
from falcon_jax.serve.client import PolicyClient, ServerError

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
INSTRUCTIONS = ["pick up the red block", "open the drawer"]
# the duration event jax records for every XLA compilation (jax._src.dispatch)
BACKEND_COMPILE_EVENT = "/jax/core/compile/backend_compile_duration"
MAX_BATCH = 4
STARTUP_S = 600  # import + checkpoint load on a loaded 2-core CI box; compiles come later
REPLY_S = 300  # one reply may include a compile of a new batch bucket


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def health(port) -> dict:
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=10) as r:
        assert r.headers["Content-Type"] == "application/json"
        return json.loads(r.read())


def wait_until(predicate, timeout_s, what):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(0.1)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


class Server:
    """The server subprocess (stdout/stderr to a log file)."""

    def __init__(self, checkpoint, log_path):
        self.port = free_port()
        self.uri = f"ws://127.0.0.1:{self.port}"
        self.log_path = log_path
        self._log = open(log_path, "w")
        env = dict(os.environ, JAX_PLATFORMS="cpu")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "falcon_jax.serve", "--checkpoint", str(checkpoint)]
            + ["--host", "127.0.0.1", "--port", str(self.port), "--max_batch", str(MAX_BATCH)]
            + ["--batch_wait_ms", "20"],
            cwd=REPO,
            env=env,
            stdout=self._log,
            stderr=subprocess.STDOUT,
        )

    def log(self) -> str:
        with open(self.log_path) as f:
            return f.read()

    def wait_ready(self):
        def up():
            if self.proc.poll() is not None:
                raise AssertionError(f"server exited early:\n{self.log()[-4000:]}")
            try:
                return health(self.port)["status"] == "ok"
            except OSError:
                return False

        wait_until(up, STARTUP_S, "the server's /healthz")

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self):
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=30)
        self._log.close()


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    root = tmp_path_factory.mktemp("serve")
    return write_micro_checkpoint(
        root / "ckpt",
        micro_config(esm=True, predictor="lstm"),
        instructions=INSTRUCTIONS,
        stats=STATS,
    )


@pytest.fixture(scope="module")
def server(checkpoint, tmp_path_factory):
    srv = Server(checkpoint, tmp_path_factory.mktemp("serve_log") / "server.log")
    try:
        srv.wait_ready()
        yield srv
    finally:
        srv.stop()


@pytest.fixture(scope="module")
def reference(checkpoint):
    """The in-process policy: ``run(frames, instruction)`` → actions of a fresh episode."""
    policy = FalconPolicy.from_checkpoint(checkpoint)

    def run(frames, instruction):
        policy.reset_all()
        return [policy({"image": f[None]}, [instruction])[0] for f in frames]

    run.policy = policy
    return run


def frames_of(seed, n=3, size=28):
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 256, (size, size, 3), dtype=np.uint8) for _ in range(n)]


def assert_actions(got, want, where=""):
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6, err_msg=where)


# ----------------------------------------------------------------------------- wire format


def test_wire_bytes_equal_openpi_msgpack_numpy_and_decoding_is_strict():
    msg = {
        "image": np.arange(12, dtype=np.uint8).reshape(2, 2, 3),
        "depth": np.linspace(0, 1, 6, dtype=np.float32).reshape(2, 3),
        "mask": np.array([True, False]),
        "k": np.int64(7),
        "instruction": "open the drawer",
        "nested": {"x": [np.float64(0.5), 1, "a"]},
    }
    ours = wire.packb(msg)
    assert ours == openpi_msgpack.packb(msg)  # byte for byte
    back = wire.unpackb(openpi_msgpack.packb(msg))
    for key in ("image", "depth", "mask"):
        assert back[key].dtype == msg[key].dtype
        np.testing.assert_array_equal(back[key], msg[key])
    assert back["k"] == 7 and back["k"].dtype == np.int64
    assert back["nested"] == {"x": [0.5, 1, "a"]} and back["instruction"] == "open the drawer"

    def ndarray(data, dtype, shape):
        return msgpack.packb(
            {"image": {b"__ndarray__": True, b"data": data, b"dtype": dtype, b"shape": shape}}
        )

    with pytest.raises(
        wire.WireError, match=r"5 data bytes for shape \(2, 3\) of \|u1 \(expected 6\)"
    ):
        wire.unpackb(ndarray(b"12345", "|u1", [2, 3]))
    with pytest.raises(wire.WireError, match=r"dtype '\|O' \(kind 'O'\) is not allowed"):
        wire.unpackb(ndarray(b"12345678", "|O", [1]))
    with pytest.raises(wire.WireError, match="unknown dtype 'float33'"):
        wire.unpackb(ndarray(b"", "float33", [0]))
    with pytest.raises(wire.WireError, match="shape must be a list of non-negative integers"):
        wire.unpackb(ndarray(b"", "|u1", [-1]))
    with pytest.raises(wire.WireError, match="not a valid msgpack message"):
        wire.unpackb(b"\xc1")
    with pytest.raises(wire.WireError, match="cannot send an array of dtype object"):
        wire.packb({"x": np.array([None])})
    assert buckets(8) == (1, 2, 4, 8) and buckets(6) == (1, 2, 4, 6) and buckets(1) == (1,)


def test_missing_cameras_are_named_by_the_engine():
    """A model with wrist view, depth and camera pose: each missing or mis-shaped input is named
    (validation runs no model, so the parameters are not needed)."""
    mc = micro_config(esm=True, depth=True, camera=True, wrist=True)
    inputs = ModelInputs.for_model(mc, {"sim": STATS}, text_length=16)
    policy = FalconPolicy(mc, None, WordTokenizer.from_instructions(INSTRUCTIONS), inputs)
    engine = PolicyEngine(policy, max_batch=2)
    assert engine.metadata()["required_keys"] == [
        "image",
        "wrist_image",
        "depth",
        "depth_mask",
        "intrinsics",
        "extrinsics",
    ]
    rng = np.random.default_rng(0)
    good = {
        "image": rng.integers(0, 256, (28, 28, 3), dtype=np.uint8),
        "wrist_image": rng.integers(0, 256, (28, 28, 3), dtype=np.uint8),
        "depth": np.ones((28, 28), np.float32),
        "depth_mask": np.ones((28, 28), bool),
        "intrinsics": np.eye(3, dtype=np.float32),
        "extrinsics": np.eye(3, 4, dtype=np.float32),
        "instruction": "open the drawer",
    }
    client = engine.new_client()
    request = engine.parse(client, good)
    assert sorted(request.frame) == [
        "depth_mask_primary",
        "depth_primary",
        "extrinsics_primary",
        "image_primary",
        "image_wrist",
        "intrinsics_primary",
    ]
    assert request.frame["image_primary"].shape == (1, 28, 28, 3)
    bad = [
        (
            {k: v for k, v in good.items() if k != "wrist_image"},
            r"needs observation\['wrist_image'\]",
        ),
        (
            {k: v for k, v in good.items() if k != "extrinsics"},
            r"needs observation\['extrinsics'\]",
        ),
        (
            dict(good, depth=np.ones((14, 14), np.float32)),
            r"observation\['depth'\]: .*H = 28 as in 'image'",
        ),
        (
            dict(good, intrinsics=np.eye(4, dtype=np.float32)),
            r"observation\['intrinsics'\]: expected \(3, 3\)",
        ),
        (
            dict(good, depth=np.full((28, 28), np.nan, np.float32)),
            "non-finite values inside depth_mask",
        ),
        (
            dict(good, depth_mask=np.ones((28, 28), np.uint8)),
            r"observation\['depth_mask'\]: expected dtype bool",
        ),
    ]
    for message, pattern in bad:
        with pytest.raises(RequestError, match=pattern):
            engine.parse(client, message)
    # nothing about the client changed on the rejected messages
    assert client.instruction == "open the drawer" and client.state is request.state


def test_warmup_message_is_a_valid_observation_of_every_required_key():
    mc = micro_config(esm=True, depth=True, camera=True, wrist=True)
    inputs = ModelInputs.for_model(mc, {"sim": STATS}, text_length=16)
    policy = FalconPolicy(mc, None, WordTokenizer.from_instructions(INSTRUCTIONS), inputs)
    engine = PolicyEngine(policy, max_batch=2)
    message = engine.warmup_message()
    assert sorted(message) == sorted(engine.required + ["instruction"])
    request = engine.parse(engine.new_client(), message)
    assert {k: v.shape for k, v in request.frame.items()} == {
        "image_primary": (1, 28, 28, 3),
        "image_wrist": (1, 28, 28, 3),
        "depth_primary": (1, 28, 28),
        "depth_mask_primary": (1, 28, 28),
        "intrinsics_primary": (1, 3, 3),
        "extrinsics_primary": (1, 3, 4),
    }


def test_warm_up_compiles_every_bucket_so_no_request_compiles(reference):
    """After warm_up no batch size compiles again on its first request (XLA's compile events are
    counted), and the answers equal those of an engine that compiles lazily."""
    compiles = []

    def listener(event, seconds, **kw):
        if event == BACKEND_COMPILE_EVENT:
            compiles.append(seconds)

    lazy, warm = PolicyEngine(reference.policy, 3), PolicyEngine(reference.policy, 3)
    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        assert warm.warm_up() > 0
        assert len(compiles) == 3  # buckets 1, 2, 3
        answers = {}
        for name, engine in (("warm", warm), ("lazy", lazy)):
            compiles.clear()
            for n in (1, 2, 3):
                requests = [
                    engine.parse(engine.new_client(), {"image": f, "instruction": text})
                    for f, text in zip(frames_of(n, n=n), INSTRUCTIONS * 2)
                ]
                answers[name, n] = [actions for _, actions in engine.run(requests)]
            assert len(compiles) == (0 if name == "warm" else 3), name
    finally:
        jax.monitoring.unregister_event_duration_listener(listener)
    for n in (1, 2, 3):
        for got, want in zip(answers["warm", n], answers["lazy", n]):
            np.testing.assert_array_equal(got, want)


class _StubEngine:
    """PolicyEngine's batching interface without a model: a request's answer is its own number;
    a request numbered < 0 makes any call it is part of fail."""

    max_batch = 4
    buckets = (1, 2, 4)

    def __init__(self):
        self.calls = []

    def bucket(self, n):
        return next(b for b in self.buckets if b >= n)

    def run(self, requests):
        ids = [r.state for r in requests]
        self.calls.append(ids)
        if any(i < 0 for i in ids):
            raise ValueError(f"bad request {min(ids)}")
        return [(i, np.full((1, 7), i, np.float32)) for i in ids]


def _request(i, signature=("image",)):
    return Request(
        client=None, frame={}, text_ids=None, text_mask=None, state=i, signature=signature
    )


def test_batcher_groups_isolates_failures_skips_cancelled_and_drains():
    async def scenario():
        engine = _StubEngine()
        batcher = Batcher(engine, batch_wait_s=0.05)
        loop = asyncio.create_task(batcher.run())
        # three of one layout share one call; one of another layout runs in its own call
        futures = [batcher.submit(_request(i)) for i in (1, 2, 3)]
        other = batcher.submit(_request(9, signature=("image", "depth")))
        left = batcher.submit(_request(4))
        left.cancel()  # its client disconnected before the batch started
        results = await asyncio.wait_for(asyncio.gather(*futures, other), 10)
        assert [float(r.actions[0, 0]) for r in results] == [1.0, 2.0, 3.0, 9.0]
        assert [r.batch_size for r in results] == [3, 3, 3, 1]
        assert sorted(map(sorted, engine.calls)) == [[1, 2, 3], [9]]
        # a failing batch is re-run request by request: only the culprit fails
        engine.calls.clear()
        good, bad = batcher.submit(_request(5)), batcher.submit(_request(-1))
        await asyncio.wait_for(asyncio.wait({good, bad}), 10)
        assert float(good.result().actions[0, 0]) == 5.0
        with pytest.raises(ValueError, match="bad request -1"):
            bad.result()
        assert engine.calls == [[5, -1], [5], [-1]]
        assert batcher.stats["failures"] == 1 and batcher.stats["requests"] == 6
        # shutdown: nothing new runs, a late request is refused by name
        batcher.shutdown()
        await asyncio.wait_for(loop, 10)
        late = batcher.submit(_request(6))
        with pytest.raises(ShuttingDown, match="the server is shutting down"):
            await late

    asyncio.run(scenario())


def test_batcher_waits_only_for_clients_that_can_still_send():
    """The wait for company ends once every connected client has a request queued: a lone client
    is served at once although the configured wait is a minute."""

    async def scenario():
        engine = _StubEngine()
        connected = [1]
        batcher = Batcher(engine, batch_wait_s=60.0, connected_clients=lambda: connected[0])
        loop = asyncio.create_task(batcher.run())
        alone = await asyncio.wait_for(batcher.submit(_request(1)), 10)
        assert alone.batch_size == 1 and engine.calls == [[1]]
        # two connected: the first request waits for the second, then both share one call
        connected[0] = 2
        first = batcher.submit(_request(2))
        await asyncio.sleep(0.2)
        assert not first.done() and engine.calls == [[1]]
        second = batcher.submit(_request(3))
        results = await asyncio.wait_for(asyncio.gather(first, second), 10)
        assert [r.batch_size for r in results] == [2, 2] and engine.calls == [[1], [2, 3]]
        batcher.shutdown()
        await asyncio.wait_for(loop, 10)

    asyncio.run(scenario())


def test_batcher_merges_clients_that_queued_during_the_previous_call():
    """Four clients in lockstep, two of them starting half a call late: the late pair queues while
    the first pair's call runs and waits (from the end of that call) for the pair just answered,
    so from the second call on every call serves all four — not two alternating pairs."""

    class SlowEngine(_StubEngine):
        def run(self, requests):
            time.sleep(0.1)
            return super().run(requests)

    async def scenario():
        engine = SlowEngine()
        batcher = Batcher(engine, batch_wait_s=0.04, connected_clients=lambda: 4)
        loop = asyncio.create_task(batcher.run())

        async def client(i, start):
            await asyncio.sleep(start)
            for _ in range(6):
                await batcher.submit(_request(i))
                await asyncio.sleep(0.002)  # the reply's way back, the next observation's way in

        await asyncio.wait_for(
            asyncio.gather(*(client(i, s) for i, s in enumerate((0, 0, 0.05, 0.05)))), 30
        )
        batcher.shutdown()
        await asyncio.wait_for(loop, 10)
        sizes = [len(c) for c in engine.calls]
        assert sizes[0] == 2 and sizes.count(4) >= 4, sizes  # alternating pairs: all 2s
        assert sum(sizes) == 24

    asyncio.run(scenario())


# ----------------------------------------------------------------------------- the server


def test_openpi_client_gets_the_in_process_policys_actions(server, reference):
    # every batch size was compiled before the server listened
    log = server.log()
    assert "falcon_jax.serve: compiled batch sizes [1, 2, 4] in" in log
    assert log.index("compiled batch sizes") < log.index("listening on ws://")
    policy = WebsocketClientPolicy(host="127.0.0.1", port=server.port)
    meta = policy.get_server_metadata()
    assert meta["server"] == "falcon_jax" and meta["required_keys"] == ["image"]
    assert (meta["window"], meta["chunk"], meta["actions_per_call"]) == (2, 2, 1)
    assert meta["execution_mode"] == "ensemble" and meta["max_batch"] == MAX_BATCH
    frames = frames_of(0)
    want = reference(frames, INSTRUCTIONS[0])
    for t, frame in enumerate(frames):  # openpi's robot clients send the instruction as "prompt"
        out = policy.infer({"image": frame, "prompt": INSTRUCTIONS[0]})
        assert out["actions"].shape == (1, 7) and out["actions"].dtype == np.float32
        assert_actions(out["actions"], want[t], f"step {t}")
        timing = out["server_timing"]
        assert timing["infer_ms"] > 0 and timing["queue_ms"] >= 0 and timing["batch_size"] == 1
        assert ("prev_total_ms" in timing) == (t > 0)
    # "reset": True starts a new episode with this frame: the reference's first step again
    out = policy.infer({"image": frames[0], "prompt": INSTRUCTIONS[0], "reset": True})
    assert_actions(out["actions"], want[0], "after reset")
    # a new instruction starts a new episode too
    other = reference(frames[:2], INSTRUCTIONS[1])
    for t in range(2):
        out = policy.infer({"image": frames[t], "prompt": INSTRUCTIONS[1]})
        assert_actions(out["actions"], other[t], f"new instruction, step {t}")
    with pytest.raises(
        RuntimeError, match=r"bad request: observation\['image'\]: expected dtype uint8"
    ):
        policy.infer({"image": frames[0].astype(np.float32), "prompt": INSTRUCTIONS[0]})
    policy._ws.close()


def test_own_client_resizes_like_the_policy_and_resets(server, reference):
    frames = frames_of(1, size=56)  # resized to the model's 28² on the server, as __call__ does
    want = reference(frames, INSTRUCTIONS[1])
    with PolicyClient(server.uri, timeout_s=REPLY_S) as client:
        assert client.metadata["image_size"] == 28
        for t, frame in enumerate(frames):
            out = client.infer({"image": frame, "instruction": INSTRUCTIONS[1]})
            assert_actions(out["actions"], want[t], f"step {t}")
        client.reset()  # control message: the next frame starts an episode
        out = client.infer({"image": frames[0], "instruction": INSTRUCTIONS[1]})
        assert_actions(out["actions"], want[0], "after reset()")
        with pytest.raises(ServerError, match=r"observation\['instruction'\] is empty"):
            client.infer({"image": frames[1], "instruction": "  "})


def test_sixteen_concurrent_clients_are_batched_and_keep_their_own_state(server, reference):
    n, steps = 16, 3
    seqs = [frames_of(100 + i, n=steps) for i in range(n)]
    instr = [INSTRUCTIONS[i % 2] for i in range(n)]
    want = [reference(seqs[i], instr[i]) for i in range(n)]
    before = health(server.port)
    got = [[None] * steps for _ in range(n)]
    errors = []
    start = threading.Barrier(n, timeout=REPLY_S)

    def drive(i):
        try:
            with PolicyClient(server.uri, timeout_s=REPLY_S) as client:
                for t in range(steps):
                    start.wait()  # every client sends step t at the same moment
                    got[i][t] = client.infer({"image": seqs[i][t], "instruction": instr[i]})
        except Exception as e:  # noqa: BLE001 - reported below
            errors.append((i, repr(e)))
            start.abort()

    threads = [threading.Thread(target=drive, args=(i,), daemon=True) for i in range(n)]
    for th in threads:
        th.start()
    for th in threads:
        th.join(timeout=3 * REPLY_S)
    assert not errors, errors
    assert all(not th.is_alive() for th in threads), "a client thread did not finish"
    for i in range(n):
        for t in range(steps):
            assert_actions(got[i][t]["actions"], want[i][t], f"client {i} step {t}")
    sizes = [got[i][t]["server_timing"]["batch_size"] for i in range(n) for t in range(steps)]
    assert max(sizes) > 1 and max(sizes) <= MAX_BATCH, sizes  # clients shared policy calls
    after = health(server.port)
    assert after["requests"] - before["requests"] == n * steps
    assert after["batches"] - before["batches"] < n * steps
    wait_until(lambda: health(server.port)["clients"] == before["clients"], 30, "clients to leave")


def _raw(server):
    ws = connect(server.uri, open_timeout=60, max_size=None, legacy=True)
    wire.unpackb(ws.recv(timeout=60))  # metadata
    return ws


def test_bad_inputs_get_named_errors_and_the_server_keeps_serving(server, reference):
    frame = frames_of(2, n=1)[0]
    good = {"image": frame, "instruction": INSTRUCTIONS[0]}

    def ndarray(data, dtype, shape):
        return {b"__ndarray__": True, b"data": data, b"dtype": dtype, b"shape": shape}

    cases = [
        (b"\xc1\x00", "bad request: not a valid msgpack message"),
        ("a text frame", "bad request: expected a binary msgpack message, got str"),
        (wire.packb([1, 2]), "bad request: a message must be a map of observation keys, got list"),
        (wire.packb(dict(good, imgae=frame)), r"unknown observation key(s) ['imgae']"),
        (wire.packb({"instruction": INSTRUCTIONS[0]}), "needs observation['image']"),
        (
            wire.packb(dict(good, image=frame[None])),
            "observation['image']: expected (H, W, 3) uint8 third-view RGB, got shape (1, 28, 28, 3)",
        ),
        (
            wire.packb(dict(good, image=frame.astype(np.float32))),
            "observation['image']: expected dtype uint8",
        ),
        (wire.packb(dict(good, image=[1, 2, 3])), "observation['image'] must be a numpy array"),
        (wire.packb({"image": frame}), "observation has no instruction"),
        (wire.packb(dict(good, instruction="")), "observation['instruction'] is empty"),
        (wire.packb(dict(good, instruction=3)), "observation['instruction'] must be a string"),
        (
            wire.packb(dict(good, prompt=INSTRUCTIONS[1])),
            "observation has both 'instruction' and 'prompt'",
        ),
        (wire.packb(dict(good, reset="yes")), "observation['reset'] must be true or false"),
        (wire.packb({}), "empty message"),
        (
            msgpack.packb(dict(good, image=ndarray(b"123", "|u1", [28, 28, 3]))),
            "bad request: array: 3 data bytes for shape (28, 28, 3)",
        ),
        (
            msgpack.packb(dict(good, image=ndarray(b"\x00" * 8, "|O", [1]))),
            "is not allowed; expected a bool, integer or float dtype",
        ),
    ]
    ws = _raw(server)
    try:
        for message, expected in cases:
            ws.send(message)
            reply = ws.recv(timeout=REPLY_S)
            assert isinstance(reply, str), f"{expected!r}: got a binary reply"
            assert expected in reply, f"expected {expected!r} in {reply!r}"
        # the same connection still serves, from a fresh episode (nothing bad touched its state)
        ws.send(wire.packb(good))
        out = wire.unpackb(ws.recv(timeout=REPLY_S))
        assert_actions(out["actions"], reference([frame], INSTRUCTIONS[0])[0])
    finally:
        ws.close()
    assert server.alive()


def test_disconnects_and_stalled_clients_leave_nothing_behind(server, reference):
    base = health(server.port)["clients"]
    frames = frames_of(3)
    want = reference(frames, INSTRUCTIONS[0])
    # 1) a client that leaves while its request is being answered
    ws = _raw(server)
    ws.send(wire.packb({"image": frames[0], "instruction": INSTRUCTIONS[0]}))
    ws.close()
    # 2) a client that sends and never reads its replies, and 3) a TCP peer stuck mid-handshake
    stalled = _raw(server)
    for _ in range(3):
        stalled.send(wire.packb({"image": frames[0], "instruction": INSTRUCTIONS[0]}))
    half = socket.create_connection(("127.0.0.1", server.port), timeout=10)
    half.sendall(b"GET / HTTP/1.1\r\nHost: 127.0.0.1\r\n")  # never finishes the request
    try:
        with PolicyClient(server.uri, timeout_s=REPLY_S) as client:
            for t, frame in enumerate(frames):
                t0 = time.monotonic()
                out = client.infer({"image": frame, "instruction": INSTRUCTIONS[0]})
                assert_actions(out["actions"], want[t], f"step {t}")
                assert time.monotonic() - t0 < 60, "a stalled client held up another one"
    finally:
        stalled.close()
        half.close()
    wait_until(lambda: health(server.port)["clients"] == base, 60, "the left clients' state to go")
    assert server.alive()


def test_remote_evaluation_runs_the_in_process_episodes(server, reference):
    """eval.py --server: the episodes are the in-process evaluator's (its own ``start`` gives the
    same initial states), and with the policy behind the server every episode ends exactly where
    the in-process actor (``FalconPolicy.step`` on every world's observation, as
    ``PolicyActor``) takes it."""
    from falcon_jax.envs import tasks as task_defs
    from falcon_jax.envs.env import EnvConfig, make_env
    from falcon_jax.policy.evaluate import EvalConfig, PolicyActor, make_episode_segments
    from falcon_jax.serve.remote_eval import evaluate_remote

    env = make_env(EnvConfig(resolution=28, shadows=False))
    task = min(task_defs.TASKS, key=lambda t: t.time_limit)
    config = EvalConfig(
        tasks=(task.name,), episodes=2, batch_size=2, resolution=28, baselines=(), videos=0
    )
    remote = evaluate_remote(server.uri, config, env=env, keep_states=True)
    policy = reference.policy

    class InProcessWorlds:
        steps_per_call = policy.steps_per_call
        execution_mode = policy.execution.mode

        def __init__(self):
            self.calls, self.state = 0, None
            self.step = jax.jit(policy.step)

        def act(self, es, live, new_episode):
            if new_episode:
                self.state = policy.init_state(2)
            ids, mask = policy.tokenize(
                [env.instructions[int(i)] for i in np.asarray(es.episode.instruction)]
            )
            self.state, actions = self.step(policy.params, self.state, es.obs, ids, mask)
            self.calls += 1
            return np.asarray(actions)

        def close(self):
            pass

    local = evaluate_remote(None, config, env=env, keep_states=True, worlds=InProcessWorlds())
    start, _ = make_episode_segments(env, PolicyActor(policy), (None, None), record=False)
    tid = jnp.full((2,), env.task_id(task.name), jnp.int32)
    vid = jnp.full((2,), env.variation_id("default"), jnp.int32)
    (es0, _), _ = jax.jit(start)(None, jax.random.PRNGKey(config.seed), tid, vid)
    (r_first, r_final), (l_first, l_final) = remote["states"][0], local["states"][0]
    for first in (r_first, l_first):
        np.testing.assert_array_equal(first.obs["image"], np.asarray(es0.obs["image"]))
        np.testing.assert_array_equal(first.obs["state"], np.asarray(es0.obs["state"]))
    np.testing.assert_array_equal(r_final.info["success"], l_final.info["success"])
    np.testing.assert_array_equal(r_final.done, l_final.done)
    np.testing.assert_array_equal(r_final.info["step"], l_final.info["step"])
    # a few ulps between the batched server call and the in-process one may move a pixel
    np.testing.assert_allclose(r_final.obs["state"], l_final.obs["state"], rtol=1e-4, atol=1e-4)
    image_diff = np.abs(r_final.obs["image"].astype(np.float32) - l_final.obs["image"])
    assert image_diff.mean() < 1.0
    assert remote["rows"] == local["rows"] and remote["rows"][0]["episodes"] == 2
    assert remote["policy_calls"] > 0


def test_sigterm_answers_the_batch_in_flight_and_closes_every_connection(server):
    """Last in the module: it stops the module's server."""
    frame = frames_of(4, n=1)[0]
    conns = [_raw(server) for _ in range(3)]
    for ws in conns:
        ws.send(wire.packb({"image": frame, "instruction": INSTRUCTIONS[1]}))
    server.proc.send_signal(signal.SIGTERM)
    for ws in conns:
        # each request was either in the batch that finished or refused by name; then a 1001 close
        try:
            reply = ws.recv(timeout=120)
        except Exception as e:  # noqa: BLE001 - closed before the request arrived
            reply = e
        if isinstance(reply, bytes):
            assert wire.unpackb(reply)["actions"].shape == (1, 7)
        elif isinstance(reply, str):
            assert reply == "unavailable: the server is shutting down", reply
        with pytest.raises(Exception) as closed:
            ws.recv(timeout=120)
        assert ws.close_code == 1001, (type(closed.value), ws.close_code)
    assert server.proc.wait(timeout=120) == 0
    assert "falcon_jax.serve: stopped" in server.log()


def test_cli_takes_the_serving_layout_switches(capsys):
    from falcon_jax.serve.__main__ import parse_args

    args = parse_args(
        ["--checkpoint", "ckpt", "--block_kernels", "pallas", "--weight_format", "float8_e4m3fn"]
    )
    assert (args.block_kernels, args.weight_format) == ("pallas", "float8_e4m3fn")
    assert parse_args(["--checkpoint", "ckpt"]).weight_format is None  # the checkpoint's weights
    with pytest.raises(SystemExit):
        parse_args(["--checkpoint", "ckpt", "--weight_format", "int8"])
    assert "invalid choice: 'int8'" in capsys.readouterr().err
