"""The wire contract: key expressions, message types, msgpack codec and validation.

This is the only module that calls msgpack or formats a key string. Every message is a msgpack map
``{"v": SCHEMA_VERSION, "kind": <kind>, ...}``; arrays travel as
``{"dtype": "<f4", "shape": [...], "data": <bytes>}``.

Decoders raise :class:`ProtocolError` (and nothing else) on any malformed payload; the caller counts
the message as rejected and drops it. Decoded arrays are read-only views on the payload unless
``copy=True`` is asked for (the view keeps the payload's bytes alive, so it never dangles).
"""

from __future__ import annotations

import math
import re
import zlib
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, NamedTuple

import msgpack
import numpy as np

# The agent's types, carried by the wire (re-exported: the codec and its callers name them from here).
from common.agent.types import (  # noqa: F401
    ACT_DIM,
    FIELD_DTYPES,
    FIELD_NAMES,
    MATRIX_FIELDS,
    MAX_N_STEPS,
    TransitionBatch,
    field_tail,
)

# 2: transitions carry n_steps (n-step returns); 3: stream numbers, durable watermarks; 4: the privileged state
# and next state beside every transition (asymmetric actor-critic; width 0 when a run does not carry them) and
# the evaluator's results
SCHEMA_VERSION = 4

MAX_BATCH = 4096
# Declared ranges of transition values: actions are in [-1, 1]; an n-step reward of the env's terms
# stays far below 1e4 and policy inputs (latents, state) far below 1e4 in magnitude. A row outside
# them is rejected: one 3e38 reward would turn every network NaN.
MAX_ABS_REWARD = 1e4
MAX_ABS_OBS = 1e4
# The route distance a drone can cover in one env step, with a wide margin (velocity actions <= 2 m/s, a
# control step of a few tens of ms, physics overshoot): the progress term's per-step bound uses it.
MAX_STEP_PROGRESS_M = 1.0


def reward_bound(env: Any, n_step: int) -> float:
    """The largest |n-step reward| the env can produce, from its reward weights (``EnvConfig``); the one place
    that knows it (the replay refuses rows beyond it, `rejected_bounds`). Per step, every term at its largest
    at once: progress ``progress_weight x lateral_weight x MAX_STEP_PROGRESS_M``, ``success_bonus``,
    ``collision_penalty``, ``gap_bonus``, ``time_penalty``, ``squeeze_cost`` (xi normalised <= 1),
    ``heading_penalty x pi`` (|yaw| <= pi), ``energy_weight x max(1, energy.max_relative_excess)`` (the rotor
    power's excess over X hover, relative to it, lies in [-1, 3.77] for the default drone: every rotor at most
    at ``max_thrust`` / (1 - ``interference_loss``)); an n-step reward sums at most ``n_step`` of them
    (gamma <= 1). With the paper's weights and 1-step returns: 160, against the protocol-wide MAX_ABS_REWARD
    of 1e4."""
    from common.sim.drone import DroneParams
    from common.sim.energy import max_relative_excess

    energy = abs(getattr(env, "energy_weight", 0.0)) * max(1.0, max_relative_excess(DroneParams()))
    per_step = (abs(env.progress_weight) * max(1.0, env.lateral_weight) * MAX_STEP_PROGRESS_M
                + abs(env.success_bonus) + abs(env.collision_penalty) + abs(env.gap_bonus) + abs(env.time_penalty)
                + abs(env.squeeze_cost) + abs(env.heading_penalty) * math.pi + energy)
    return min(MAX_ABS_REWARD, per_step * max(1, int(n_step)))


def obs_bound(env: Any) -> float:
    """The largest |observation entry| the env can produce (``EnvConfig``): in state mode the env clips every
    entry to ``STATE_BOUND``; in depth mode the VAE's latents declare no range, so the protocol's MAX_ABS_OBS."""
    if getattr(env, "obs_mode", "depth") == "state":
        from common.sim.env import STATE_BOUND

        return float(STATE_BOUND)
    return MAX_ABS_OBS


def state_bound() -> float:
    """The largest |privileged state entry| (the env clips every entry to ``STATE_BOUND``)."""
    from common.sim.env import STATE_BOUND

    return float(STATE_BOUND)


MAX_NAME_LEN = 64
MAX_WEIGHT_TENSORS = 64
MAX_WEIGHT_ELEMENTS = 1 << 24  # total float32 elements in one weights message (64 MiB)
MAX_STATS_FIELDS = 256
MAX_STATS_LIST = 64
MAX_STR_LEN = 1024
CONTROL_COMMANDS = frozenset({"shutdown"})

_NAME_RE = re.compile(r"[A-Za-z0-9_-]+")
_INT_MAX = (1 << 63) - 1
_INT_MIN = -(1 << 63)
# Stream numbers (see Stream): row indices (first row, base, first + n, the replay's received and durable
# marks) stay at or below 2**53 (exact in a float, in JSON, in any stats sum over many actors: no counter
# of the replay can overflow int64 from them); an incarnation is an opaque random id of at most 2**62
# (an actor draws randbits(62) + 1), never added to anything.
MAX_STREAM_ROW = 1 << 53
MAX_INCARNATION = 1 << 62
MAX_STREAM_INT = MAX_STREAM_ROW  # (the row bound, under its older name)


class ProtocolError(ValueError):
    """A payload that does not follow the wire contract."""


def _short(x: object) -> str:
    r = repr(x)
    return r if len(r) <= 80 else r[:77] + "..."


# --------------------------------------------------------------------------------------------- keys


def _check_name(what: str, value: object) -> str:
    if not isinstance(value, str) or len(value) > MAX_NAME_LEN or not _NAME_RE.fullmatch(value):
        raise ValueError(
            f"{what} must match [A-Za-z0-9_-]+ and be at most {MAX_NAME_LEN} chars, got {value!r}"
        )
    return value


def _id_or_star(value: object) -> str:
    return "*" if value == "*" else _check_name("id", value)


@dataclass(frozen=True)
class Keys:
    """Key expressions of one run, all under ``mac/<run>/``."""

    run: str

    def __post_init__(self) -> None:
        _check_name("run name", self.run)

    @property
    def prefix(self) -> str:
        return f"mac/{self.run}"

    def transitions(self, actor_id: str) -> str:
        return f"{self.prefix}/transitions/{_check_name('actor id', actor_id)}"

    @property
    def transitions_all(self) -> str:
        return f"{self.prefix}/transitions/*"

    @property
    def weights(self) -> str:
        return f"{self.prefix}/weights"

    @property
    def replay_sample(self) -> str:
        return f"{self.prefix}/replay/sample"

    def stats(self, service: str, id: str) -> str:
        """``id="*"`` gives the subscription expression for every instance of ``service``."""
        return f"{self.prefix}/stats/{_check_name('service', service)}/{_id_or_star(id)}"

    @property
    def stats_all(self) -> str:
        return f"{self.prefix}/stats/**"

    def alive(self, service: str, id: str) -> str:
        """``id="*"`` gives the subscription expression for every instance of ``service``."""
        return f"{self.prefix}/alive/{_check_name('service', service)}/{_id_or_star(id)}"

    @property
    def alive_all(self) -> str:
        return f"{self.prefix}/alive/**"

    @property
    def control(self) -> str:
        return f"{self.prefix}/control"

    @property
    def flow(self) -> str:
        """Replay -> actors back-pressure (``encode_flow``)."""
        return f"{self.prefix}/replay/flow"

    @property
    def evaluation(self) -> str:
        """Evaluator -> learner: each held-out evaluation with the weights it flew (``encode_evaluation``)."""
        return f"{self.prefix}/evaluator/result"

    def service_and_id(self, key: object) -> tuple[str, str]:
        """``(service, id)`` from a ``stats/<service>/<id>`` or ``alive/<service>/<id>`` key."""
        parts = str(key).split("/")
        if (
            len(parts) != 5
            or parts[:2] != ["mac", self.run]
            or parts[2] not in ("stats", "alive")
            or not all(_NAME_RE.fullmatch(p) for p in parts[3:])
        ):
            raise ProtocolError(f"expected {self.prefix}/(stats|alive)/<service>/<id>, got {str(key)!r}")
        return parts[3], parts[4]

    def actor_of(self, key: object) -> str:
        """The actor id of a ``transitions/<actor_id>`` key."""
        parts = str(key).split("/")
        if len(parts) != 4 or parts[:3] != ["mac", self.run, "transitions"] or not _NAME_RE.fullmatch(
            parts[3]
        ):
            raise ProtocolError(f"expected {self.prefix}/transitions/<actor_id>, got {str(key)!r}")
        return parts[3]


# ------------------------------------------------------------------------------------------ messages


# Whitelist of wire dtypes accepted per field (all map to the field's own dtype today).
_ALLOWED_DTYPES = {f: {d.str: d} for f, d in FIELD_DTYPES.items()}


class SampleRequest(NamedTuple):
    n: int
    request_id: int


class SampleReply(NamedTuple):
    request_id: int
    batch: TransitionBatch | None  # None: not ready, see reason
    reason: str


class Stats(NamedTuple):
    service: str
    id: str
    fields: dict[str, Any]


# -------------------------------------------------------------------------------------- primitives


def _pack(kind: str, body: dict[str, Any]) -> bytes:
    body["v"] = SCHEMA_VERSION
    body["kind"] = kind
    return msgpack.packb(body, use_bin_type=True)


def _unpack(payload: object, kind: str) -> dict[str, Any]:
    if not isinstance(payload, bytes | bytearray | memoryview):
        to_bytes = getattr(payload, "to_bytes", None)  # zenoh.ZBytes, without importing zenoh here
        if not callable(to_bytes):
            raise ProtocolError(f"expected a bytes payload, got {type(payload).__name__}")
        payload = to_bytes()
    try:
        # Limits from the protocol's own bounds, applied while parsing: a crafted header cannot make
        # the parser allocate more than the payload's own size (a 2 MB "array of 10^9 items" fails at once).
        msg = msgpack.unpackb(payload, raw=False, max_bin_len=len(payload), max_str_len=MAX_STR_LEN,
                              max_array_len=MAX_STATS_LIST, max_map_len=MAX_STATS_FIELDS, max_ext_len=0)
    except Exception as exc:  # msgpack raises many types (ValueError, TypeError, StackError, ...)
        raise ProtocolError(f"not a valid msgpack message: {exc}") from exc
    if type(msg) is not dict:
        raise ProtocolError(f"expected a msgpack map, got {type(msg).__name__}")
    v = msg.get("v")
    if type(v) is not int or v != SCHEMA_VERSION:
        raise ProtocolError(f"schema version: expected {SCHEMA_VERSION}, got {_short(v)}")
    if msg.get("kind") != kind:
        raise ProtocolError(f"message kind: expected {kind!r}, got {_short(msg.get('kind'))}")
    return msg


def _get_int(msg: dict, key: str, lo: int, hi: int) -> int:
    x = msg.get(key)
    if type(x) is not int or not lo <= x <= hi:
        raise ProtocolError(f"{key}: expected an int in [{lo}, {hi}], got {_short(x)}")
    return x


def _get_name(msg: dict, key: str) -> str:
    x = msg.get(key)
    if type(x) is not str or len(x) > MAX_NAME_LEN or not _NAME_RE.fullmatch(x):
        raise ProtocolError(f"{key}: expected a name matching [A-Za-z0-9_-]+, got {_short(x)}")
    return x


def _array_to_wire(arr: np.ndarray, dtype: np.dtype, name: str) -> dict[str, Any]:
    arr = np.ascontiguousarray(arr, dtype=dtype)
    if dtype.kind == "f" and not np.isfinite(arr).all():
        raise ValueError(f"{name}: expected finite floats, got NaN or inf")
    data = arr.data if arr.size else b""
    # A CRC-32 per array catches corruption that still decodes (a flipped bit in a float).
    return {"dtype": dtype.str, "shape": list(arr.shape), "data": data, "crc": zlib.crc32(data)}


def _array_header(obj: object, name: str, allowed: dict[str, np.dtype]) -> tuple[np.dtype, list[int], object]:
    """``(dtype, shape, data)`` of a wire array; the caller bounds the shape before ``_array_body``."""
    if type(obj) is not dict:
        raise ProtocolError(f"{name}: expected an array map, got {type(obj).__name__}")
    name_ = obj.get("dtype")
    dtype = allowed.get(name_) if type(name_) is str else None
    if dtype is None:
        raise ProtocolError(f"{name}: dtype expected one of {sorted(allowed)}, got {obj.get('dtype')!r:.40}")
    shape = obj.get("shape")
    if type(shape) is not list or not all(type(d) is int and d >= 0 for d in shape):
        raise ProtocolError(f"{name}: shape expected a list of non-negative ints, got {shape!r:.80}")
    return dtype, shape, (obj.get("data"), obj.get("crc"))


def _array_body(name: str, dtype: np.dtype, shape: list[int], data_crc: object, copy: bool) -> np.ndarray:
    data, crc = data_crc
    nbytes = math.prod(shape) * dtype.itemsize
    if type(data) is not bytes or len(data) != nbytes:
        got = len(data) if isinstance(data, bytes) else type(data).__name__
        raise ProtocolError(f"{name}: data expected {nbytes} bytes for shape {shape}, got {got}")
    arr = np.frombuffer(data, dtype=dtype).reshape(shape)
    if dtype.kind == "f":
        if not np.isfinite(arr).all():
            raise ProtocolError(f"{name}: expected finite floats, got NaN or inf")
    elif dtype.kind == "b" and arr.size and arr.view(np.uint8).max() > 1:
        raise ProtocolError(f"{name}: bool bytes must be 0 or 1")
    if type(crc) is not int or zlib.crc32(data) != crc:
        raise ProtocolError(f"{name}: CRC-32 mismatch (corrupted data), expected {crc!r:.20}")
    return arr.copy() if copy else arr


# ------------------------------------------------------------------------------------- transitions


def _batch_to_wire(batch: TransitionBatch) -> dict[str, Any]:
    if not isinstance(batch, TransitionBatch) or not isinstance(batch.obs, np.ndarray) or batch.obs.ndim != 2:
        got = getattr(getattr(batch, "obs", None), "shape", type(batch).__name__)
        raise ValueError(f"expected a TransitionBatch with obs of shape (n, obs_dim), got {got}")
    n = len(batch)
    for f in FIELD_NAMES:
        arr = getattr(batch, f)
        want_ndim = 2 if f in MATRIX_FIELDS else 1
        if not isinstance(arr, np.ndarray) or arr.ndim != want_ndim or arr.shape[0] != n:
            got = getattr(arr, "shape", type(arr).__name__)
            raise ValueError(f"TransitionBatch.{f}: expected {want_ndim}-d with {n} rows, got {got}")
    if batch.next_obs.shape != batch.obs.shape:
        raise ValueError(f"TransitionBatch: next_obs shape {batch.next_obs.shape} != obs {batch.obs.shape}")
    if batch.next_state.shape != batch.state.shape:
        raise ValueError(f"TransitionBatch: next_state shape {batch.next_state.shape} != state {batch.state.shape}")
    return {f: _array_to_wire(getattr(batch, f), FIELD_DTYPES[f], f) for f in FIELD_NAMES}


def _batch_from_wire(obj: object, obs_dim: int, act_dim: int, max_batch: int, copy: bool,
                     state_dim: int = 0) -> TransitionBatch:
    if type(obj) is not dict or len(obj) != len(FIELD_NAMES):
        got = _short(sorted(map(str, obj))) if isinstance(obj, dict) else type(obj).__name__
        raise ProtocolError(f"fields: expected {list(FIELD_NAMES)}, got {got}")
    n = -1
    arrays = {}
    for f in FIELD_NAMES:
        if f not in obj:
            raise ProtocolError(f"fields: missing {f!r}, got {_short(sorted(map(str, obj)))}")
        dtype, shape, data = _array_header(obj[f], f, _ALLOWED_DTYPES[f])
        tail = field_tail(f, obs_dim, act_dim, state_dim)
        if len(shape) != 1 + len(tail) or tuple(shape[1:]) != tail or not 1 <= shape[0] <= max_batch:
            want = ", ".join(["n", *map(str, tail)])
            raise ProtocolError(
                f"{f}: shape expected [{want}] with 1 <= n <= {max_batch}, got {_short(shape)}"
            )
        if n < 0:
            n = shape[0]
        elif shape[0] != n:
            raise ProtocolError(f"{f}: expected {n} rows like the other fields, got {shape[0]}")
        arrays[f] = _array_body(f, dtype, shape, data, copy)
    for f, bound in (("reward", MAX_ABS_REWARD), ("obs", MAX_ABS_OBS), ("next_obs", MAX_ABS_OBS), ("action", 1.0),
                     ("state", MAX_ABS_OBS), ("next_state", MAX_ABS_OBS)):
        a = arrays[f]
        if a.size and float(np.abs(a).max()) > bound:
            raise ProtocolError(f"{f}: values must lie in [-{bound:g}, {bound:g}], got {float(np.abs(a).max()):.3g}")
    steps = arrays["n_steps"]
    if steps.size and (int(steps.min()) < 1 or int(steps.max()) > MAX_N_STEPS):
        lo, hi = int(steps.min()), int(steps.max())
        raise ProtocolError(f"n_steps: expected values in [1, {MAX_N_STEPS}], got {lo}..{hi}")
    return TransitionBatch(**arrays)


class Stream(NamedTuple):
    """Where a transitions message sits in its actor's stream: the actor process's ``incarnation``
    (random per start), the stream index of the message's first row (rows are numbered from 0) and
    ``base``, the oldest row the actor still holds for a resend (rows before it are durable or gone)."""

    incarnation: int
    first_seq: int
    base: int = 0


class TransitionsMessage(NamedTuple):
    actor: str
    batch: TransitionBatch
    stream: Stream | None  # None: an unnumbered message (benchmarks, tools): stored without dedup


def encode_transitions(actor_id: str, batch: TransitionBatch, stream: Stream | None = None) -> bytes:
    """A batch of transitions from one actor (put on ``Keys.transitions(actor_id)``)."""
    _check_name("actor id", actor_id)
    body: dict[str, Any] = {"actor": actor_id, "fields": _batch_to_wire(batch)}
    if stream is not None:
        problem = stream_problem(list(stream), len(batch))
        if problem:
            raise ValueError(f"stream: {problem}")
        body["stream"] = list(stream)
    return _pack("transitions", body)


def decode_transition_message(
    payload: bytes, obs_dim: int, act_dim: int, max_batch: int = MAX_BATCH, copy: bool = False, state_dim: int = 0
) -> TransitionsMessage:
    """Actor id, batch and stream position; raises ProtocolError on anything malformed. ``state_dim``: the width
    of the privileged state the run carries (0: none)."""
    msg = _unpack(payload, "transitions")
    actor = _get_name(msg, "actor")
    stream = msg.get("stream")
    batch = _batch_from_wire(msg.get("fields"), obs_dim, act_dim, max_batch, copy, state_dim)
    if stream is not None:
        problem = stream_problem(stream, len(batch))
        if problem:
            raise ProtocolError(f"stream: {problem}")
        stream = Stream(*stream)
    return TransitionsMessage(actor, batch, stream)


def stream_problem(stream: object, n: int) -> str:
    """Why ``[incarnation, first_seq, base]`` of an n-row message is out of bounds ("" when it is fine)."""
    if type(stream) is not list or len(stream) != 3 or not all(type(x) is int for x in stream):
        return f"expected [incarnation, first_seq, base] of ints, got {_short(stream)}"
    inc, first, base = stream
    if not 0 <= inc <= MAX_INCARNATION:
        return f"incarnation expected in [0, 2**62], got {inc}"
    if not 0 <= base <= first or first + n > MAX_STREAM_ROW:
        return f"expected 0 <= base {base} <= first_seq {first} and first_seq + {n} rows <= 2**53"
    return ""


def decode_transitions(
    payload: bytes, obs_dim: int, act_dim: int, max_batch: int = MAX_BATCH, copy: bool = False, state_dim: int = 0
) -> tuple[str, TransitionBatch]:
    """``(actor_id, batch)``; raises ProtocolError on anything malformed."""
    m = decode_transition_message(payload, obs_dim, act_dim, max_batch, copy, state_dim)
    return m.actor, m.batch


# ------------------------------------------------------------------------------------------ sample


def encode_sample_request(n: int, request_id: int) -> bytes:
    """Ask the replay service for ``n`` uniformly sampled transitions."""
    if type(n) is not int or not 1 <= n <= MAX_BATCH:
        raise ValueError(f"n: expected an int in [1, {MAX_BATCH}], got {n!r}")
    if type(request_id) is not int or not 0 <= request_id <= _INT_MAX:
        raise ValueError(f"request_id: expected an int in [0, 2**63), got {request_id!r}")
    return _pack("sample_request", {"n": n, "request_id": request_id})


def decode_sample_request(payload: bytes, max_n: int = MAX_BATCH) -> SampleRequest:
    msg = _unpack(payload, "sample_request")
    return SampleRequest(_get_int(msg, "n", 1, max_n), _get_int(msg, "request_id", 0, _INT_MAX))


def encode_sample_reply(request_id: int, batch: TransitionBatch | None, reason: str = "") -> bytes:
    """A sampled batch, or ``batch=None`` with the reason it is not ready (rate limit, too few stored)."""
    if type(request_id) is not int or not 0 <= request_id <= _INT_MAX:
        raise ValueError(f"request_id: expected an int in [0, 2**63), got {request_id!r}")
    if not isinstance(reason, str) or len(reason) > MAX_STR_LEN:
        raise ValueError(f"reason: expected a str of at most {MAX_STR_LEN} chars, got {reason!r:.80}")
    if batch is None and not reason:
        reason = "not ready"
    body = {"request_id": request_id, "reason": reason}
    body["fields"] = None if batch is None else _batch_to_wire(batch)
    return _pack("sample_reply", body)


def decode_sample_reply(
    payload: bytes, obs_dim: int, act_dim: int, max_batch: int = MAX_BATCH, copy: bool = True, state_dim: int = 0
) -> SampleReply:
    """Decoded arrays are writable copies by default (the learner hands them to torch)."""
    msg = _unpack(payload, "sample_reply")
    request_id = _get_int(msg, "request_id", 0, _INT_MAX)
    reason = msg.get("reason")
    if type(reason) is not str or len(reason) > MAX_STR_LEN:
        raise ProtocolError(f"reason: expected a str of at most {MAX_STR_LEN} chars, got {reason!r:.80}")
    fields_obj = msg.get("fields", ...)
    if fields_obj is ...:
        raise ProtocolError("sample_reply: missing 'fields' (a batch map or nil)")
    if fields_obj is None:
        if not reason:
            raise ProtocolError("sample_reply without a batch must say why (empty reason)")
        return SampleReply(request_id, None, reason)
    return SampleReply(request_id, _batch_from_wire(fields_obj, obs_dim, act_dim, max_batch, copy, state_dim), reason)


# ----------------------------------------------------------------------------------------- weights

_F32 = {"<f4": np.dtype("<f4")}
# Weights may travel as float16 (half the bytes of a broadcast); they are always handed over as float32.
WEIGHT_DTYPES = {"float32": np.dtype("<f4"), "float16": np.dtype("<f2")}
_WEIGHT_WIRE = {d.str: d for d in WEIGHT_DTYPES.values()}


def encode_weights(version: int, tensors: Mapping[str, np.ndarray], dtype: str = "float32") -> bytes:
    """Actor weights tagged with a monotonically increasing version, as float32 or (``dtype="float16"``) float16.
    A value beyond float16's range (|x| > 65 504) is a ValueError: send that message as float32."""
    if dtype not in WEIGHT_DTYPES:
        raise ValueError(f"dtype: expected one of {sorted(WEIGHT_DTYPES)}, got {dtype!r}")
    if type(version) is not int or not 0 <= version <= _INT_MAX:
        raise ValueError(f"version: expected an int in [0, 2**63), got {version!r}")
    return _pack("weights", {"version": version, "tensors": _tensors_to_wire(tensors, dtype)})


def _tensors_to_wire(tensors: Mapping[str, np.ndarray], dtype: str = "float32") -> dict[str, Any]:
    if not 1 <= len(tensors) <= MAX_WEIGHT_TENSORS:
        raise ValueError(f"tensors: expected 1..{MAX_WEIGHT_TENSORS} arrays, got {len(tensors)}")
    wire = {}
    for name, arr in tensors.items():
        if not isinstance(name, str) or not 0 < len(name) <= MAX_STR_LEN:
            raise ValueError(f"tensor name: expected a non-empty str, got {name!r:.80}")
        if dtype == "float16" and np.abs(np.asarray(arr)).max(initial=0.0) > np.finfo(np.float16).max:
            raise ValueError(f"{name}: a value beyond float16's range; send these weights as float32")
        wire[name] = _array_to_wire(arr, WEIGHT_DTYPES[dtype], name)
    return wire


def decode_weights(
    payload: bytes, expected: Mapping[str, tuple[int, ...]] | None = None
) -> tuple[int, dict[str, np.ndarray]]:
    """``(version, {name: float32 array})`` (float16 on the wire is widened), checked against ``expected``
    names/shapes when given."""
    msg = _unpack(payload, "weights")
    return _get_int(msg, "version", 0, _INT_MAX), _tensors_from_wire(msg.get("tensors"), expected)


def _tensors_from_wire(wire: object, expected: Mapping[str, tuple[int, ...]] | None) -> dict[str, np.ndarray]:
    if type(wire) is not dict or not 1 <= len(wire) <= MAX_WEIGHT_TENSORS:
        got = len(wire) if isinstance(wire, dict) else type(wire).__name__
        raise ProtocolError(f"tensors: expected a map of 1..{MAX_WEIGHT_TENSORS} arrays, got {got}")
    if expected is not None and set(wire) != set(expected):
        missing, extra = set(expected) - set(wire), set(wire) - set(expected)
        raise ProtocolError(f"tensors: missing {sorted(missing)}, unexpected {sorted(map(str, extra))}")
    budget = MAX_WEIGHT_ELEMENTS
    out = {}
    for name, obj in wire.items():
        if type(name) is not str or not 0 < len(name) <= MAX_STR_LEN:
            raise ProtocolError(f"tensor name: expected a non-empty str, got {name!r:.80}")
        dtype, shape, data = _array_header(obj, name, _WEIGHT_WIRE)
        if expected is not None and tuple(shape) != tuple(expected[name]):
            raise ProtocolError(f"{name}: shape expected {list(expected[name])}, got {_short(shape)}")
        if len(shape) > 4 or any(d > MAX_WEIGHT_ELEMENTS for d in shape):
            raise ProtocolError(
                f"{name}: expected at most 4 dims of <= {MAX_WEIGHT_ELEMENTS}, got {_short(shape)}"
            )
        budget -= math.prod(shape)
        if budget < 0:
            raise ProtocolError(f"tensors: expected at most {MAX_WEIGHT_ELEMENTS} elements in total")
        out[name] = _array_body(name, dtype, shape, data, copy=True).astype(np.float32, copy=False)
    return out


# -------------------------------------------------------------------------------------- evaluation

# The figures an evaluation message carries: rates in [0, 1], counts, and the env steps / wall time it was taken at.
EVAL_RATES = ("success_rate", "gap_pass_rate", "collision_rate", "timeout_rate", "out_of_bounds_rate")
MAX_EVAL_EPISODES = 100_000


class Evaluation(NamedTuple):
    version: int  # the weights version flown
    episodes: int
    seed: int  # first scene seed of the block
    env_steps: int  # env steps of the run when the weights were taken
    figures: dict[str, float]  # EVAL_RATES and mean_return
    tensors: dict[str, np.ndarray]  # the actor's weights that were flown


def encode_evaluation(version: int, episodes: int, seed: int, env_steps: int, figures: Mapping[str, float],
                      tensors: Mapping[str, np.ndarray]) -> bytes:
    """A held-out evaluation of weights `version` over `episodes` scenes from `seed`, with those weights."""
    for name, x, hi in (("version", version, _INT_MAX), ("episodes", episodes, MAX_EVAL_EPISODES),
                        ("seed", seed, _INT_MAX), ("env_steps", env_steps, MAX_STREAM_ROW)):
        if type(x) is not int or not (1 if name == "episodes" else 0) <= x <= hi:
            raise ValueError(f"{name}: expected an int in range, got {x!r}")
    figs = {}
    for k in (*EVAL_RATES, "mean_return"):
        x = float(figures[k])
        if not math.isfinite(x) or (k in EVAL_RATES and not 0.0 <= x <= 1.0) or abs(x) > MAX_ABS_REWARD * 1e3:
            raise ValueError(f"{k}: expected a finite figure (a rate in [0, 1]), got {x!r}")
        figs[k] = x
    return _pack("evaluation", {"version": version, "episodes": episodes, "seed": seed, "env_steps": env_steps,
                                "figures": figs, "tensors": _tensors_to_wire(tensors)})


def decode_evaluation(payload: bytes, expected: Mapping[str, tuple[int, ...]]) -> Evaluation:
    """Checked like every message: ints in range, rates in [0, 1], the weights' names and shapes as `expected`."""
    msg = _unpack(payload, "evaluation")
    version = _get_int(msg, "version", 0, _INT_MAX)
    episodes = _get_int(msg, "episodes", 1, MAX_EVAL_EPISODES)
    seed = _get_int(msg, "seed", 0, _INT_MAX)
    env_steps = _get_int(msg, "env_steps", 0, MAX_STREAM_ROW)
    raw = msg.get("figures")
    if type(raw) is not dict:
        raise ProtocolError(f"figures: expected a map, got {_short(raw)}")
    figures = {}
    for k in (*EVAL_RATES, "mean_return"):
        x = raw.get(k)
        if type(x) not in (int, float) or not math.isfinite(x) or abs(x) > MAX_ABS_REWARD * 1e3 or (
                k in EVAL_RATES and not 0.0 <= x <= 1.0):
            raise ProtocolError(f"figures.{k}: expected a finite number (a rate in [0, 1]), got {_short(x)}")
        figures[k] = float(x)
    return Evaluation(version, episodes, seed, env_steps, figures, _tensors_from_wire(msg.get("tensors"), expected))


# ------------------------------------------------------------------------------------ stats/control

_SCALARS = (bool, int, float, str, type(None))


def _clean_scalar(key: str, x: object) -> object:
    if type(x) is float and not math.isfinite(x):
        return None
    if isinstance(x, np.generic):
        x = x.item()
        return _clean_scalar(key, x)
    if type(x) not in _SCALARS:
        raise ValueError(f"stats field {key!r}: expected int/float/str/bool/None, got {type(x).__name__}")
    if type(x) is int and not _INT_MIN <= x <= _INT_MAX:  # a counter saturates: stats never fail on it
        return max(_INT_MIN, min(_INT_MAX, x))
    if type(x) is str and len(x) > MAX_STR_LEN:
        raise ValueError(f"stats field {key!r}: str longer than {MAX_STR_LEN} chars")
    return x


def encode_stats(service: str, id: str, fields: Mapping[str, Any]) -> bytes:
    """Flat counters/rates; non-finite floats are sent as None."""
    _check_name("service", service)
    _check_name("id", id)
    if len(fields) > MAX_STATS_FIELDS:
        raise ValueError(f"stats: expected at most {MAX_STATS_FIELDS} fields, got {len(fields)}")
    clean: dict[str, Any] = {}
    for k, x in fields.items():
        if not isinstance(k, str) or not 0 < len(k) <= MAX_NAME_LEN * 2:
            raise ValueError(f"stats field name: expected a short non-empty str, got {k!r:.80}")
        if isinstance(x, list | tuple):
            if len(x) > MAX_STATS_LIST:
                raise ValueError(f"stats field {k!r}: expected a list of <= {MAX_STATS_LIST}, got {len(x)}")
            clean[k] = [_clean_scalar(k, e) for e in x]
        else:
            clean[k] = _clean_scalar(k, x)
    return _pack("stats", {"service": service, "id": id, "fields": clean})


def _check_stat_scalar(k: str, x: object) -> None:
    t = type(x)
    if t not in _SCALARS:
        raise ProtocolError(f"stats field {k!r}: expected a scalar, got {t.__name__}")
    if t is float and not math.isfinite(x):  # type: ignore[arg-type]
        raise ProtocolError(f"stats field {k!r}: expected a finite float or nil, got {x}")
    if t is str and len(x) > MAX_STR_LEN:  # type: ignore[arg-type]
        raise ProtocolError(f"stats field {k!r}: str longer than {MAX_STR_LEN} chars")


def decode_stats(payload: bytes) -> Stats:
    msg = _unpack(payload, "stats")
    service, id_ = _get_name(msg, "service"), _get_name(msg, "id")
    flds = msg.get("fields")
    if type(flds) is not dict or len(flds) > MAX_STATS_FIELDS:
        raise ProtocolError(f"stats fields: expected a map of <= {MAX_STATS_FIELDS} entries")
    for k, x in flds.items():
        if type(k) is not str or not 0 < len(k) <= MAX_NAME_LEN * 2:
            raise ProtocolError(f"stats field name: expected a short non-empty str, got {k!r:.80}")
        if type(x) is list:
            if len(x) > MAX_STATS_LIST:
                raise ProtocolError(f"stats field {k!r}: list longer than {MAX_STATS_LIST}")
            for e in x:
                _check_stat_scalar(k, e)
        else:
            _check_stat_scalar(k, x)
    return Stats(service, id_, flds)


class ActorMark(NamedTuple):
    """The replay's view of one actor's stream: rows received in order, and rows made durable."""

    incarnation: int
    received: int
    durable: int


class Flow(NamedTuple):
    insert_ok: bool
    size: int
    epoch: int  # random per replay process start: a new value means a restarted replay
    actors: dict[str, ActorMark]
    page: int = 0  # the marks are split over `pages` messages: actor a's mark is in page flow_page(a, pages)
    pages: int = 1
    inserted: int = 0  # rows the run has taken in, ever (its env steps: the actors' share of --max-steps)


MAX_FLOW_ACTORS = MAX_STATS_FIELDS - 8  # marks in one flow message (a msgpack map the decoder bounds)
MAX_FLOW_PAGES = 4096


def flow_page(actor: str, pages: int) -> int:
    """The flow page that carries ``actor``'s mark (stable: CRC-32 of the id, so every side agrees)."""
    return zlib.crc32(actor.encode()) % pages if pages > 1 else 0


def paginate_marks(actors: Mapping[str, ActorMark]) -> list[dict[str, ActorMark]]:
    """Split marks into pages of at most MAX_FLOW_ACTORS, each actor in page ``flow_page(actor, len(pages))``."""
    pages = max(1, -(-len(actors) // (MAX_FLOW_ACTORS // 2)))
    while True:
        out: list[dict[str, ActorMark]] = [{} for _ in range(pages)]
        for a, m in actors.items():
            out[flow_page(a, pages)][a] = m
        if max(len(p) for p in out) <= MAX_FLOW_ACTORS or pages >= MAX_FLOW_PAGES:
            return out
        pages *= 2


def encode_flow(insert_ok: bool, size: int, epoch: int = 0, actors: Mapping[str, ActorMark] | None = None,
                page: int = 0, pages: int = 1, inserted: int | None = None) -> bytes:
    """Replay -> actors: whether inserts are welcome now, the stored item count, the rows taken in ever
    (`inserted`, default `size`), and per actor the received and durable watermarks (actors resend what is
    not durable yet after a replay restart).
    More actors than MAX_FLOW_ACTORS go out in several messages (`paginate_marks`), page of pages."""
    inserted = size if inserted is None else inserted
    if type(insert_ok) is not bool:
        raise ValueError(f"insert_ok: expected a bool, got {insert_ok!r}")
    for name, x in (("size", size), ("epoch", epoch), ("inserted", inserted)):
        if type(x) is not int or not 0 <= x <= _INT_MAX:
            raise ValueError(f"{name}: expected an int >= 0, got {x!r}")
    if type(pages) is not int or type(page) is not int or not 0 <= page < pages <= MAX_FLOW_PAGES:
        raise ValueError(f"page {page!r} of {pages!r}: expected 0 <= page < pages <= {MAX_FLOW_PAGES}")
    actors = dict(actors or {})
    if len(actors) > MAX_FLOW_ACTORS:
        raise ValueError(f"actors: at most {MAX_FLOW_ACTORS} actors per flow message, got {len(actors)}")
    marks = {_check_name("actor id", a): _check_mark(a, m) for a, m in actors.items()}
    body = {"insert_ok": insert_ok, "size": size, "epoch": epoch, "actors": marks, "inserted": inserted}
    if pages > 1:
        body.update(page=page, pages=pages)
    return _pack("flow", body)


def _check_mark(actor: str, m: object) -> list[int]:
    vals = list(m) if isinstance(m, tuple | list) else None
    if (vals is None or len(vals) != 3 or not all(type(v) is int for v in vals) or not 0 <= vals[0] <= MAX_INCARNATION
            or not all(0 <= v <= MAX_STREAM_ROW for v in vals[1:])):
        raise ValueError(f"actors[{actor}]: expected [incarnation <= 2**62, received, durable <= 2**53], "
                         f"got {_short(m)}")
    return vals


def decode_flow_state(payload: bytes) -> Flow:
    msg = _unpack(payload, "flow")
    ok = msg.get("insert_ok")
    if type(ok) is not bool:
        raise ProtocolError(f"insert_ok: expected a bool, got {_short(ok)}")
    raw = msg.get("actors", {})
    if type(raw) is not dict:
        raise ProtocolError(f"actors: expected a map, got {_short(raw)}")
    actors = {}
    for a, m in raw.items():
        if type(a) is not str or not _NAME_RE.fullmatch(a) or len(a) > MAX_NAME_LEN:
            raise ProtocolError(f"actors: expected actor ids as keys, got {_short(a)}")
        if type(m) is not list or len(m) != 3 or not all(type(x) is int and 0 <= x <= _INT_MAX for x in m):
            raise ProtocolError(f"actors[{a}]: expected [incarnation, received, durable], got {_short(m)}")
        actors[a] = ActorMark(*m)
    pages = _get_int(msg, "pages", 1, MAX_FLOW_PAGES) if "pages" in msg else 1
    page = _get_int(msg, "page", 0, pages - 1) if "page" in msg else 0
    size = _get_int(msg, "size", 0, _INT_MAX)
    inserted = _get_int(msg, "inserted", 0, _INT_MAX) if "inserted" in msg else size
    return Flow(ok, size, _get_int(msg, "epoch", 0, _INT_MAX), actors, page, pages, inserted)


def decode_flow(payload: bytes) -> tuple[bool, int]:
    """``(insert_ok, size)``."""
    f = decode_flow_state(payload)
    return f.insert_ok, f.size


def encode_control(command: str) -> bytes:
    """A run-wide command (put on ``Keys.control``)."""
    if command not in CONTROL_COMMANDS:
        raise ValueError(f"command: expected one of {sorted(CONTROL_COMMANDS)}, got {command!r}")
    return _pack("control", {"command": command})


def decode_control(payload: bytes) -> str:
    cmd = _unpack(payload, "control").get("command")
    if type(cmd) is not str or cmd not in CONTROL_COMMANDS:
        raise ProtocolError(f"command: expected one of {sorted(CONTROL_COMMANDS)}, got {cmd!r:.80}")
    return cmd
