"""Per-client policy state and dynamic batching of concurrent clients into one jitted call.

:class:`PolicyEngine` sits on :class:`~falcon_jax.policy.FalconPolicy`'s public API
(``init_state``, ``validate_observations``, ``tokenize``, and the two halves of ``__call__``:
``model_frame``, the host-side resize, and ``step_inputs``, the jittable step): every client owns
a batch-1 ``PolicyState`` (history window, ensembling buffers), and one jitted call runs the
clients of a batch together — their states concatenated along the batch axis inside the jitted
function and split again on the way out, so a batch costs one dispatch. Batches are padded
(repeating their first request) to the next of 1, 2, 4, … and ``max_batch``, so at most
``ceil(log2(max_batch)) + 1`` programs are compiled per model-input layout.

:class:`Batcher` is the asyncio side: requests queue up; the first one waits at most
``batch_wait_s`` (counted from its arrival or, if later, from the end of the previous call) for
others with the same model-input layout (keys, shapes, dtypes), up to ``max_batch`` — and not at
all once every connected client has a request queued (a client sends its next observation only
after its reply, so nobody else can join: a lone client pays no wait).
Frames are resized to the model's input on arrival (as ``__call__`` does), so clients with
different camera resolutions share batches. The batch runs in a worker thread while
the event loop keeps receiving, so the next batch forms during the current one. A failing batch is
re-run one request at a time, so one bad request fails alone.
"""

from __future__ import annotations

import asyncio
import collections
import concurrent.futures
import dataclasses
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from falcon_jax.data.inputs import OBSERVATION_KEYS
from falcon_jax.policy.adapters.common import check_text

# What one client sends per step, without a batch axis: key -> (description, shape, dtype).
# ``H, W`` are the client's image size (the policy resizes to the model's input); depth and its
# mask are resized with the third-view image, so they must have its H, W.
OBSERVATION_SPEC: dict[str, tuple[str, tuple, Any]] = {
    "image": ("(H, W, 3) uint8 third-view RGB", ("H", "W", 3), np.uint8),
    "secondary_image": ("(h2, w2, 3) uint8 second-view RGB", ("h2", "w2", 3), np.uint8),
    "wrist_image": ("(h, w, 3) uint8 wrist RGB", ("h", "w", 3), np.uint8),
    "depth": ("(H, W) float32 depth in metres", ("H", "W"), np.float32),
    "depth_mask": ("(H, W) bool valid-depth mask", ("H", "W"), np.bool_),
    "intrinsics": ("(3, 3) float32 camera matrix", (3, 3), np.float32),
    "extrinsics": ("(3, 4) float32 world-to-camera pose", (3, 4), np.float32),
}
# The language instruction: "instruction", or "prompt" (the key openpi's robot clients send).
INSTRUCTION_KEYS = ("instruction", "prompt")
# ``"reset": True`` starts a new episode before this observation (or alone: a control message).
RESET_KEY = "reset"
PROTOCOL_VERSION = 1


class RequestError(ValueError):
    """A client message the server cannot act on; the text names the problem."""


class ShuttingDown(RuntimeError):
    """The server stopped taking new batches."""


def required_keys(policy) -> list[str]:
    """The observation keys the policy's ``inputs`` asset needs (what ``validate_observations``
    demands), "image" first."""
    inputs = policy.inputs
    keys = [OBSERVATION_KEYS[v] for v in ("primary", "secondary", "wrist") if v in inputs.views]
    if inputs.use_depth:
        keys += ["depth", "depth_mask"]
    if inputs.use_camera:
        keys += ["intrinsics", "extrinsics"]
    return keys


def buckets(max_batch: int) -> tuple[int, ...]:
    """Padded batch sizes: powers of two below ``max_batch``, then ``max_batch`` itself."""
    if max_batch < 1:
        raise ValueError(f"max_batch must be >= 1, got {max_batch}")
    out = [1 << i for i in range(max_batch.bit_length()) if (1 << i) < max_batch]
    return tuple(out + [max_batch])


@dataclasses.dataclass
class ClientState:
    """One connection's policy memory. ``state`` is a batch-1 ``PolicyState``; ``instruction`` the
    episode's instruction (a different one starts a new episode) with its tokens (1, L)."""

    client_id: int
    state: Any
    instruction: str | None = None
    text_ids: np.ndarray | None = None
    text_mask: np.ndarray | None = None
    calls: int = 0  # policy calls since the episode started


@dataclasses.dataclass
class Request:
    """One validated observation of one client, ready to batch.

    ``frame``: model input key -> (1, ...) numpy array at the model's size; ``text_ids`` / ``text_mask``: (1, L); ``state``: the
    client's batch-1 state at submission; ``signature``: what must match to share a batch.
    """

    client: ClientState
    frame: dict[str, np.ndarray]
    text_ids: np.ndarray
    text_mask: np.ndarray
    state: Any
    signature: tuple
    arrival: float = 0.0
    future: asyncio.Future | None = None


@dataclasses.dataclass
class Result:
    """A request's answer: the client's next state and its actions (k, 7), with timings."""

    state: Any
    actions: np.ndarray
    infer_ms: float
    queue_ms: float
    batch_size: int


class PolicyEngine:
    """Validation, per-client state and the batched jitted policy call (no asyncio here).

    Args:
      policy: a :class:`~falcon_jax.policy.FalconPolicy`.
      max_batch: the most clients one call serves.
    """

    def __init__(self, policy, max_batch: int = 8):
        self.policy = policy
        self.max_batch = int(max_batch)
        self.buckets = buckets(self.max_batch)
        self.required = required_keys(policy)
        # Immutable arrays, so every new episode shares them. Committed to the device like the
        # states the jitted step returns: jit compiles committed and uncommitted inputs apart.
        self._fresh_state = jax.device_put(policy.init_state(1), jax.devices()[0])
        self._step = jax.jit(self._batched_step)
        self._next_id = 0

    # ------------------------------------------------------------------ metadata

    def metadata(self) -> dict:
        """What the server sends on connect (and serves on /healthz)."""
        p = self.policy
        mc = p.model_config
        return {
            "server": "falcon_jax",
            "protocol_version": PROTOCOL_VERSION,
            "required_keys": list(self.required),
            "optional_keys": [k for k in OBSERVATION_SPEC if k not in self.required],
            "observation_spec": {k: v[0] for k, v in OBSERVATION_SPEC.items()},
            "instruction_keys": list(INSTRUCTION_KEYS),
            "reset_key": RESET_KEY,
            "image_size": int(mc.image_size),
            "window": int(p.window),
            "chunk": int(p.chunk),
            "execution_mode": p.execution.mode,
            "actions_per_call": int(p.steps_per_call),
            "action_dim": 7,
            "max_batch": self.max_batch,
        }

    # ------------------------------------------------------------------ clients

    def new_client(self) -> ClientState:
        self._next_id += 1
        return ClientState(client_id=self._next_id, state=self._fresh_state)

    def reset_client(self, client: ClientState) -> None:
        client.state = self._fresh_state
        client.instruction = client.text_ids = client.text_mask = None
        client.calls = 0

    # ------------------------------------------------------------------ validation

    def _check_array(self, key: str, value: Any, sizes: dict) -> np.ndarray:
        description, shape, dtype = OBSERVATION_SPEC[key]
        if not isinstance(value, np.ndarray):
            raise RequestError(
                f"observation[{key!r}] must be a numpy array {description}, "
                f"got {type(value).__name__}"
            )
        if value.ndim != len(shape):
            raise RequestError(
                f"observation[{key!r}]: expected {description}, got shape {value.shape} "
                "(one environment per client: no batch axis)"
            )
        for dim, (want, got) in enumerate(zip(shape, value.shape)):
            if isinstance(want, str):
                if sizes.setdefault(want, got) != got:
                    raise RequestError(
                        f"observation[{key!r}]: expected {description} with {want} = "
                        f"{sizes[want]} as in 'image', got shape {value.shape}"
                    )
                if got < 1:
                    raise RequestError(
                        f"observation[{key!r}]: empty dimension {dim} in {value.shape}"
                    )
            elif got != want:
                raise RequestError(
                    f"observation[{key!r}]: expected {description}, got shape {value.shape}"
                )
        if value.dtype != dtype:
            raise RequestError(
                f"observation[{key!r}]: expected dtype {np.dtype(dtype).name} ({description}), "
                f"got {value.dtype.name}"
            )
        return value

    def _instruction(self, message: Mapping) -> str:
        given = [k for k in INSTRUCTION_KEYS if k in message]
        if not given:
            raise RequestError(
                f"observation has no instruction: send it as {INSTRUCTION_KEYS[0]!r} "
                f"(or {INSTRUCTION_KEYS[1]!r}); got keys {sorted(map(str, message))}"
            )
        if len(given) > 1:
            raise RequestError(f"observation has both {given[0]!r} and {given[1]!r}; send one")
        return check_text(message, given[0], RequestError)

    def parse(self, client: ClientState, message: Any) -> Request | None:
        """A decoded message → a :class:`Request`, or None for a reset-only control message.

        Nothing about ``client`` changes unless the whole message is valid.
        """
        if not isinstance(message, Mapping):
            raise RequestError(
                f"a message must be a map of observation keys, got {type(message).__name__}"
            )
        bad = [k for k in message if not isinstance(k, str)]
        if bad:
            raise RequestError(f"observation keys must be strings, got {bad[:3]!r}")
        reset = message.get(RESET_KEY, False)
        if not isinstance(reset, (bool, np.bool_)):
            raise RequestError(
                f"observation[{RESET_KEY!r}] must be true or false, got {type(reset).__name__}"
            )
        if set(message) <= {RESET_KEY}:  # control message: forget this client's episode
            if not reset:
                raise RequestError(f"empty message: send observations or {{{RESET_KEY!r}: true}}")
            self.reset_client(client)
            return None
        known = set(OBSERVATION_SPEC) | set(INSTRUCTION_KEYS) | {RESET_KEY}
        unknown = sorted(k for k in message if k not in known)
        if unknown:
            raise RequestError(
                f"unknown observation key(s) {unknown}; expected {sorted(OBSERVATION_SPEC)} "
                f"+ one of {list(INSTRUCTION_KEYS)} (+ {RESET_KEY!r})"
            )
        missing = [k for k in self.required if k not in message]
        if missing:
            raise RequestError(
                f"this policy needs observation[{missing[0]!r}] "
                f"({OBSERVATION_SPEC[missing[0]][0]}), but it is missing "
                f"(required: {self.required})"
            )
        sizes: dict = {}
        obs = {}
        for key in OBSERVATION_SPEC:  # "image" first: it fixes H, W
            if key in message:
                obs[key] = self._check_array(key, message[key], sizes)[None]
        text = self._instruction(message)
        try:  # the policy's own checks (e.g. non-finite depth inside the mask), then its resize
            self.policy.validate_observations(obs, batch=1)
            frame = {k: np.asarray(v) for k, v in self.policy.model_frame(obs).items()}
        except ValueError as e:
            raise RequestError(str(e)) from e
        if reset or text != client.instruction:  # a new instruction starts a new episode
            ids, mask = self.policy.tokenize([text])
            self.reset_client(client)
            client.instruction, client.text_ids, client.text_mask = text, ids, mask
        signature = tuple((k, v.shape, v.dtype.str) for k, v in sorted(frame.items()))
        return Request(client, frame, client.text_ids, client.text_mask, client.state, signature)

    # ------------------------------------------------------------------ the batched call

    def _batched_step(self, params, states: tuple, frame, text_ids, text_mask):
        """``len(states)`` batch-1 states + (n, ...) model inputs → (n batch-1 states, actions
        (n, k, 7))."""
        state = jax.tree.map(lambda *xs: jnp.concatenate(xs, axis=0), *states)
        state, actions = self.policy.step_inputs(params, state, frame, text_ids, text_mask)
        split = tuple(jax.tree.map(lambda x, i=i: x[i : i + 1], state) for i in range(len(states)))
        return split, actions

    def bucket(self, n: int) -> int:
        return next(b for b in self.buckets if b >= n)

    def warmup_message(self) -> dict:
        """A valid observation of the required keys at the model's input size (blank images, a
        pinhole camera at the origin), for :meth:`warm_up`."""
        s = int(self.policy.model_config.image_size)
        message: dict[str, Any] = {"instruction": "warm up"}
        for key in self.required:
            _, shape, dtype = OBSERVATION_SPEC[key]
            message[key] = np.zeros(tuple(s if isinstance(d, str) else d for d in shape), dtype)
        if "depth_mask" in message:
            message["depth_mask"][:] = True
        if "intrinsics" in message:
            message["intrinsics"][:] = [[s, 0, s / 2], [0, s, s / 2], [0, 0, 1]]
        if "extrinsics" in message:
            message["extrinsics"][:, :3] = np.eye(3)
        return message

    def _inputs(self, requests: Sequence[Request]) -> tuple:
        """Requests → the step's arguments, padded (repeating the first) to their bucket."""
        padded = list(requests) + [requests[0]] * (self.bucket(len(requests)) - len(requests))
        frame = {k: np.concatenate([r.frame[k] for r in padded]) for k in padded[0].frame}
        ids = np.concatenate([r.text_ids for r in padded])
        mask = np.concatenate([r.text_mask for r in padded])
        return self.policy.params, tuple(r.state for r in padded), frame, ids, mask

    def warm_up(self) -> float:
        """Compiles the step of every bucket for the required-keys layout, all at once in threads
        (XLA compiles outside the GIL), so no client's first request waits for a compiler; returns
        the seconds it took. Compilation only: nothing runs on the device, so no two programs
        execute concurrently (which XLA's CUDA-graph command buffers do not survive). jit keeps
        what ``lower(...).compile()`` built for the same arguments, so :meth:`run` dispatches those
        executables through jit's own fast path."""
        request = self.parse(self.new_client(), self.warmup_message())

        def compile_bucket(b: int) -> None:
            self._step.lower(*self._inputs([request] * b)).compile()

        t0 = time.perf_counter()
        with concurrent.futures.ThreadPoolExecutor(max_workers=len(self.buckets)) as pool:
            list(pool.map(compile_bucket, self.buckets))
        return time.perf_counter() - t0

    def run(self, requests: Sequence[Request]) -> list[tuple[Any, np.ndarray]]:
        """Runs requests of one signature as one padded call → per request (state, actions (k, 7)).

        Blocking (the caller runs it in a worker thread)."""
        n = len(requests)
        if not 1 <= n <= self.max_batch:
            raise ValueError(f"a batch holds 1..{self.max_batch} requests, got {n}")
        states, actions = self._step(*self._inputs(requests))
        actions = np.asarray(actions)  # waits for the device
        return [(states[i], actions[i]) for i in range(n)]


class Batcher:
    """Collects concurrent requests into batches for a :class:`PolicyEngine` (see module docstring).

    Args:
      engine: the policy engine.
      batch_wait_s: how long the oldest queued request waits for company.
      connected_clients: the number of clients that can still send a request (the server's open
        connections); the wait ends once that many are queued. None: always wait the full time.
    """

    def __init__(
        self,
        engine: PolicyEngine,
        batch_wait_s: float = 0.002,
        connected_clients: Callable[[], int] | None = None,
    ):
        if batch_wait_s < 0:
            raise ValueError(f"batch_wait_s must be >= 0, got {batch_wait_s}")
        self.engine = engine
        self.batch_wait_s = float(batch_wait_s)
        self.connected_clients = connected_clients
        self._queue: collections.deque[Request] = collections.deque()
        self._arrived = asyncio.Event()
        self._stopping = False
        self._free_since = float("-inf")  # event-loop time the last batch was answered
        self.stats = collections.Counter(requests=0, batches=0, padded_slots=0, failures=0)

    def submit(self, request: Request) -> asyncio.Future:
        """Queues ``request``; the returned future resolves to a :class:`Result` (or raises).

        Cancelling the future (a client that left) drops the request if it has not run yet."""
        loop = asyncio.get_running_loop()
        request.future = loop.create_future()
        request.arrival = loop.time()
        if self._stopping:
            request.future.set_exception(ShuttingDown("the server is shutting down"))
        else:
            self._queue.append(request)
            self._arrived.set()
        return request.future

    def _prune(self) -> None:
        while self._queue and self._queue[0].future.done():  # cancelled by a client that left
            self._queue.popleft()

    def _same(self, signature: tuple) -> int:
        return sum(1 for r in self._queue if r.signature == signature and not r.future.done())

    def _nobody_else_can_join(self) -> bool:
        """Every connected client has a request queued (each has at most one in flight)."""
        if self.connected_clients is None:
            return False
        queued = sum(1 for r in self._queue if not r.future.done())
        return queued >= self.connected_clients()

    def _take(self, signature: tuple) -> list[Request]:
        batch, rest = [], collections.deque()
        for r in self._queue:
            if r.future.done():
                continue
            if r.signature == signature and len(batch) < self.engine.max_batch:
                batch.append(r)
            else:
                rest.append(r)
        self._queue = rest
        return batch

    def _run_isolating(self, batch: list[Request]) -> list:
        """The batch in one call; if that fails, each request alone (so only the culprit fails)."""
        try:
            return self.engine.run(batch)
        except Exception as e:  # noqa: BLE001 - reported to the client(s), never crashes the server
            if len(batch) == 1:
                return [e]
        out = []
        for r in batch:
            try:
                out.append(self.engine.run([r])[0])
            except Exception as e:  # noqa: BLE001
                out.append(e)
        return out

    async def run(self) -> None:
        """The batching loop; returns after :meth:`shutdown` once the batch in flight is answered."""
        loop = asyncio.get_running_loop()
        while True:
            self._prune()
            if not self._queue:
                if self._stopping:
                    return
                self._arrived.clear()
                await self._arrived.wait()
                continue
            first = self._queue[0]
            # Waiting counts from when the device became free, not from arrival: requests that
            # queued during the previous call would otherwise leave at once without the clients
            # that call just answered, and the clients would settle into alternating part-batches.
            deadline = max(first.arrival, self._free_since) + self.batch_wait_s
            while (
                not self._stopping
                and self._same(first.signature) < self.engine.max_batch
                and not self._nobody_else_can_join()
            ):
                remaining = deadline - loop.time()
                if remaining <= 0:
                    break
                self._arrived.clear()
                try:
                    await asyncio.wait_for(self._arrived.wait(), remaining)
                except TimeoutError:
                    break
            if self._stopping:
                break
            batch = self._take(first.signature)
            if not batch:
                continue
            started = loop.time()
            t0 = time.perf_counter()
            outcomes = await asyncio.to_thread(self._run_isolating, batch)
            infer_ms = (time.perf_counter() - t0) * 1e3
            self.stats["requests"] += len(batch)
            self.stats["batches"] += 1
            self.stats["padded_slots"] += self.engine.bucket(len(batch)) - len(batch)
            for r, outcome in zip(batch, outcomes):
                if r.future.done():  # the client left while its batch ran
                    continue
                if isinstance(outcome, Exception):
                    self.stats["failures"] += 1
                    r.future.set_exception(outcome)
                else:
                    state, actions = outcome
                    r.future.set_result(
                        Result(
                            state=state,
                            actions=actions,
                            infer_ms=infer_ms,
                            queue_ms=(started - r.arrival) * 1e3,
                            batch_size=len(batch),
                        )
                    )
            self._free_since = loop.time()
            if self._stopping:
                break
        # stopping: whatever did not start gets a clear answer
        for r in self._queue:
            if not r.future.done():
                r.future.set_exception(ShuttingDown("the server is shutting down"))
        self._queue.clear()

    def shutdown(self) -> None:
        """Stops taking new batches; the batch in flight still completes and is answered."""
        self._stopping = True
        self._arrived.set()
