"""The wire format of `fasa serve`: openpi's msgpack + numpy encoding, and what a request must hold.

Messages are msgpack maps. A numpy array travels as the map openpi's
``openpi_client.msgpack_numpy`` writes, ``{b"__ndarray__": True, b"data": bytes, b"dtype":
dtype.str, b"shape": shape}`` and a numpy scalar as ``{b"__npgeneric__": True, b"data": item,
b"dtype": dtype.str}`` (the marker keys are msgpack *bin* values, as openpi's packer writes
Python bytes). Arrays of object, void (structured or subarray) and complex dtype are refused
both ways: an object array is what pickle-based encodings smuggle code through, and openpi
refuses all three.

A request may also carry what asynchronous execution asks of its chunk (:mod:`fasa.request`, real-time chunking),
for a policy that can inpaint (the metadata's ``guide_horizon`` is then a number):

- ``delay``: an int D >= 0, the control steps from this request to its chunk (at most the metadata's
  ``delay_limit``). With it, the reply's ``actions`` hold the policy's whole window, ``guide_horizon`` actions from
  the step of the request's newest observation, instead of ``act_horizon``.
- ``prefix``: (n, action dims) float32 or float64 actions, in the env's units, for the chunk's first n indices
  (needs ``delay``, with D <= n <= ``guide_horizon``): the actions the robot executes while the chunk is computed,
  then the rest of the chunk it runs now. The first D are kept exactly, the rest pulled toward it with RTC's
  decaying weights (:func:`fasa.request.rtc_weights`).

A request with neither is answered as before, bit for bit (openpi's clients send neither).

Everything a client can get wrong raises :class:`ProtocolError` with a one-line message that
names the key and what was expected; the server sends that line back as a text frame (what
openpi's client raises as an error) and keeps the connection open. Needs numpy and msgpack,
no torch.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from typing import Any

import msgpack
import numpy as np

DEFAULT_MAX_MESSAGE_BYTES = 1 << 20
"""The largest request `fasa serve` reads (1 MiB, the websockets default): a camera request of the
shipped 64-pixel policy is about 25 KB. A bigger message closes its connection with code 1009
(message too big) before it is read into memory; other connections are not affected."""

DEFAULT_MAX_CONNECTIONS = 64
"""Open connections `fasa serve` holds at most (each one robot); above it a handshake is answered 503."""

DEFAULT_ASSEMBLY_TIMEOUT_S = 10.0
"""Seconds a client may take from a message's first byte to its last (a 1 MiB message at 1 Mbit/s
takes 8 s); a message still unfinished then closes its connection with 1008 (policy violation)."""

DEFAULT_MAX_BUFFERED_BYTES = 32 << 20
"""What all connections together may hold of messages the server has not read yet (32 MiB: 32
messages of the largest size at once). Above it the connection holding the most is closed with
1013 (try again later), so a crowd of half-sent messages cannot grow the server's memory."""

DEFAULT_IDLE_TIMEOUT_S = 120.0
"""Seconds an open connection may send no message (a robot asks several times a second; a request being
answered does not count); then it is closed with 1008, so silent sockets cannot hold every slot of
``--max-connections`` for ever."""

DEFAULT_SHUTDOWN_GRACE_S = 5.0
"""Seconds requests in flight get to finish after SIGTERM or SIGINT (``docker stop`` kills after 10)."""

SHUTDOWN_CLOSE_S = 2.0
"""Seconds a client gets, after the grace period, to answer the server's 1001 close frame; then its TCP
connection is dropped, as is any handshake still arriving (else one silent client would hold the exit
for websockets' 10 s close and open timeouts, past ``docker stop``'s kill)."""

FORCE_SHAPE = (6,)
"""The force a request may carry: the two fingers' net contact forces, 3 numbers each (newtons)."""

OPTIONAL_KEYS = ("force", "reset", "seed")
"""Keys a request may carry besides the policy's observation keys."""

GUIDE_KEYS = ("prefix", "delay")
"""Keys a request to a policy that can inpaint may carry besides (asynchronous execution)."""

PREFIX_LIMIT = 1e6
"""The largest magnitude a prefix action may have: an env's actions lie within a few units; far beyond, the
normalized prefix overflows the denoiser's float32 arithmetic, so such a prefix is refused up front."""

SEED_RANGE = (0, 2**64 - 1)
"""A request's ``seed`` seeds a torch.Generator, which takes an unsigned 64-bit number."""

_REFUSED_KINDS = {"O": "object", "V": "void", "c": "complex"}

MSGPACK_MAX_DEPTH = 1024
"""msgpack's reader nests at most this many arrays and maps (its C stack); deeper is refused."""

STATE_LIMIT_STD = 1e6
"""A request's ``state`` must lie within ``mean ± STATE_LIMIT_STD · std`` of the policy's normalizer,
per dim. Demonstrations lie within a few standard deviations; far beyond, the normalized input
overflows the denoiser's float32 activations into NaN actions (or the normalizer itself into inf),
so such a state is refused up front instead of running the sampler twice for an error."""


class ProtocolError(ValueError):
    """A message the server cannot use; its text is the one-line reply the client gets."""


def one_line(text: str) -> str:
    """``text`` on one line: whitespace runs (newlines included) become one space."""
    return " ".join(str(text).split())


def _refuse_dtype(dtype: np.dtype) -> None:
    if dtype.kind in _REFUSED_KINDS:
        raise ProtocolError(f"arrays of {_REFUSED_KINDS[dtype.kind]} dtype ({dtype.str}) are not accepted")


def pack_array(obj: Any) -> Any:
    """msgpack's ``default`` hook: numpy arrays and scalars as openpi encodes them."""
    if isinstance(obj, (np.ndarray, np.generic)):
        _refuse_dtype(obj.dtype)
    if isinstance(obj, np.ndarray):
        return {b"__ndarray__": True, b"data": obj.tobytes(), b"dtype": obj.dtype.str, b"shape": obj.shape}
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    return obj


def _marker(obj: dict, name: str) -> Any:
    # openpi writes the marker keys as bytes; a client in another language may write strings
    key = name.encode()
    return obj[key] if key in obj else obj.get(name)


def _dtype(text: Any) -> np.dtype:
    if isinstance(text, bytes):
        text = text.decode("ascii", "replace")
    if not isinstance(text, str):
        raise ProtocolError(f"an encoded array's dtype must be a string, got {type(text).__name__}")
    try:
        dtype = np.dtype(text)
    except TypeError:
        raise ProtocolError(f"an encoded array has an unknown dtype {text!r}") from None
    _refuse_dtype(dtype)
    return dtype


def unpack_array(obj: dict) -> Any:
    """msgpack's ``object_hook``: a map openpi's ``pack_array`` wrote back to a numpy array or scalar."""
    if _marker(obj, "__ndarray__") is not None:
        dtype = _dtype(_marker(obj, "dtype"))
        data, shape = _marker(obj, "data"), _marker(obj, "shape")
        if not isinstance(data, bytes):
            raise ProtocolError(f"an encoded array's data must be bytes, got {type(data).__name__}")
        if not isinstance(shape, (list, tuple)) or not all(
            isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in shape
        ):
            raise ProtocolError(f"an encoded array's shape must be a list of sizes >= 0, got {shape!r}")
        expected = dtype.itemsize * math.prod(shape)
        if len(data) != expected:
            raise ProtocolError(
                f"an encoded {dtype.str} array of shape {list(shape)} needs {expected} bytes of data, got {len(data)}"
            )
        try:
            return np.ndarray(buffer=data, dtype=dtype, shape=tuple(shape))
        except ValueError as error:  # more dimensions than numpy holds, or a size past its index range
            described = f"shape {list(shape)}" if len(shape) <= 8 else f"{len(shape)} dimensions"
            raise ProtocolError(
                f"an encoded {dtype.str} array of {described} is not one numpy can make ({one_line(error)})"
            ) from None
    if _marker(obj, "__npgeneric__") is not None:
        dtype = _dtype(_marker(obj, "dtype"))
        data = _marker(obj, "data")
        if dtype.kind in "iu" and isinstance(data, int) and not isinstance(data, bool):
            info = np.iinfo(dtype)
            if not info.min <= data <= info.max:
                raise ProtocolError(
                    f"an encoded numpy scalar {data} is outside its dtype {dtype.str}'s range [{info.min}, {info.max}]"
                )
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("error")  # numpy warns (overflow, deprecated casts) where it should refuse
                value = dtype.type(data)
        except (TypeError, ValueError, OverflowError, Warning) as error:
            # numpy's own text can run over several lines: its first sentence says enough
            reason = one_line(str(error).split("\n")[0]) or type(error).__name__
            raise ProtocolError(
                f"an encoded numpy scalar {data!r:.40} does not fit its dtype {dtype.str} ({reason})"
            ) from None
        if dtype.kind in "iub" and value.item() != data:
            raise ProtocolError(f"an encoded numpy scalar {data!r:.40} does not fit its dtype {dtype.str}")
        return value
    return obj


def packb(obj: Any) -> bytes:
    """One message, as openpi's ``msgpack_numpy.packb`` writes it."""
    return msgpack.packb(obj, default=pack_array)


def unpackb(data: bytes) -> Any:
    """One message back to Python and numpy values; anything malformed is a ProtocolError.

    Arrays come back read-only, viewing ``data`` (as openpi's ``unpackb`` gives them).
    """
    try:
        return msgpack.unpackb(data, object_hook=unpack_array)
    except ProtocolError:
        raise
    except Exception as error:  # msgpack raises several kinds (ExtraData, FormatError, StackError, ValueError)
        raise ProtocolError(f"not a msgpack message: {_msgpack_problem(data, error)}") from None


def _msgpack_problem(data: bytes, error: Exception) -> str:
    """What msgpack found wrong, in words (its own messages are often empty)."""
    from msgpack.exceptions import ExtraData, FormatError, StackError

    if isinstance(error, StackError):
        return f"nested deeper than msgpack's limit of {MSGPACK_MAX_DEPTH} arrays and maps"
    if isinstance(error, ExtraData):
        return f"{len(error.extra)} bytes follow the first msgpack value (a message is one value)"
    if isinstance(error, FormatError):
        reader = msgpack.Unpacker(object_hook=lambda obj: None)  # find where: the hook cannot fail here
        reader.feed(data)
        try:
            reader.unpack()
        except FormatError:
            at = reader.tell()
            if at < len(data):
                return f"byte 0x{data[at]:02x} at offset {at} starts no msgpack type"
        except Exception:
            pass
        return "a byte starts no msgpack type"
    text = one_line(str(error))
    if "is not allowed for map key" in text:
        return f"a map key is of type {text.split()[0]} (keys must be strings)"
    if "incomplete input" in text:
        return f"the {len(data)} bytes end inside a msgpack value"
    return f"{type(error).__name__}: {text}" if text else type(error).__name__


@dataclass(frozen=True)
class ArraySpec:
    """An array a request must hold: its shape and dtype."""

    shape: tuple[int | None, ...]
    """None: any length along that axis (a policy that does not say its state's length checks it itself)."""
    dtype: str
    """A numpy dtype name (``float32``, ``uint8``)."""

    def describe(self) -> str:
        return f"{self.dtype} array of shape {['any' if n is None else n for n in self.shape]}"

    def fits(self, shape: tuple[int, ...]) -> bool:
        if len(shape) != len(self.shape):
            return False
        return all(n is None or n == m for n, m in zip(self.shape, shape, strict=True))

    def to_dict(self) -> dict:
        return {"shape": list(self.shape), "dtype": self.dtype}


@dataclass(frozen=True)
class RequestSpec:
    """What a policy's requests hold: its observation keys, each an array of fixed shape and dtype."""

    observation: dict[str, ArraySpec]
    finite: tuple[str, ...] = ("state",)
    """The observation keys that must hold no NaN or inf (the float ones)."""
    bounds: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    """Per observation key, the lowest and highest value of each dim of its last axis (the range the
    policy's normalizer represents, :data:`STATE_LIMIT_STD`); values outside are refused."""
    guide: GuideSpec | None = None
    """What a request's ``prefix`` and ``delay`` may be (None: the policy cannot inpaint; both are refused)."""

    @property
    def keys(self) -> tuple[str, ...]:
        return tuple(self.observation)

    @property
    def optional(self) -> tuple[str, ...]:
        """The keys a request may hold besides the observation's."""
        return OPTIONAL_KEYS + (GUIDE_KEYS if self.guide is not None else ())


@dataclass(frozen=True)
class GuideSpec:
    """A policy's window for asynchronous execution: its chunks from the newest observation's step."""

    act_dim: int
    act_horizon: int
    """The actions a chunk runs before the next request starts."""
    window: int
    """``guide_horizon``: the actions a guided chunk holds."""

    @property
    def delay_limit(self) -> int:
        """The largest delay: what a chunk holds past act_horizon, at most act_horizon (as ``fasa eval --delay``)."""
        return min(self.window - self.act_horizon, self.act_horizon)


@dataclass
class Request:
    """A validated request."""

    observation: dict[str, np.ndarray]
    force: np.ndarray | None = None
    reset: bool = False
    seed: int | None = None
    extra: dict = field(default_factory=dict)
    delay: int | None = None
    """The control steps from the request to its chunk (None: a request as before, its chunk of act_horizon)."""
    prefix: np.ndarray | None = None
    """(n, act_dim) actions the chunk's first n indices keep (the first ``delay``) or lean toward (the rest)."""


def _describe(value: Any) -> str:
    if isinstance(value, np.ndarray):
        return f"{value.dtype} array of shape {list(value.shape)}"
    return type(value).__name__


def _check_array(key: str, value: Any, spec: ArraySpec) -> np.ndarray:
    if not isinstance(value, np.ndarray) or value.dtype != np.dtype(spec.dtype) or not spec.fits(value.shape):
        raise ProtocolError(f"{key}: expected a {spec.describe()}, got {_describe(value)}")
    return value


def _check_finite(key: str, value: np.ndarray) -> None:
    if not np.isfinite(value).all():
        bad = np.argwhere(~np.isfinite(value))[0]
        raise ProtocolError(f"{key}: holds {value[tuple(bad)]} at index {bad.tolist()} (must be finite)")


def _check_bounds(key: str, value: np.ndarray, low: np.ndarray, high: np.ndarray) -> None:
    outside = (value < low) | (value > high)
    if outside.any():
        bad = tuple(np.argwhere(outside)[0])
        dim = bad[-1]
        raise ProtocolError(
            f"{key}: holds {value[bad]:.6g} at index {list(map(int, bad))}, outside [{low[dim]:.6g}, {high[dim]:.6g}], "
            f"the range the policy's normalizer represents for that dim (mean ± {STATE_LIMIT_STD:g} std)"
        )


def validate_request(message: Any, spec: RequestSpec) -> Request:
    """A decoded message as a :class:`Request`, or a ProtocolError naming what is wrong.

    The map must hold exactly the policy's observation keys plus any of ``force`` (a float32 or
    float64 array of shape [6], newtons), ``reset`` (a bool) and ``seed`` (an int in [0, 2**64)), and for a policy
    that can inpaint (``spec.guide``) ``delay`` and ``prefix`` (see the module). Float arrays must be finite. Arrays
    are copied, so the request owns writable memory.
    """
    if not isinstance(message, dict):
        raise ProtocolError(f"a request must be a msgpack map, got {type(message).__name__}")
    not_text = [k for k in message if not isinstance(k, str)]
    if not_text:
        raise ProtocolError(f"request keys must be strings, got {not_text[0]!r}")
    missing = [k for k in spec.keys if k not in message]
    if missing:
        raise ProtocolError(
            f"missing key {missing[0]!r}: a request needs {list(spec.keys)} (and may hold {list(spec.optional)})"
        )
    if spec.guide is None:
        asked = [key for key in GUIDE_KEYS if key in message]
        if asked:
            raise ProtocolError(
                f"{asked[0]}: this policy cannot inpaint (its generate takes no guide, or it states no guide_horizon); "
                "send requests without prefix and delay"
            )
    extra = sorted(k for k in message if k not in spec.keys and k not in spec.optional)
    if extra:
        raise ProtocolError(
            f"unexpected key {extra[0]!r}: a request holds {list(spec.keys)} and optionally {list(spec.optional)}"
        )
    observation = {}
    for key, array_spec in spec.observation.items():
        value = _check_array(key, message[key], array_spec)
        if key in spec.finite:
            _check_finite(key, value)
        if key in spec.bounds:
            _check_bounds(key, value, *spec.bounds[key])
        observation[key] = np.array(value)
    request = Request(observation=observation)
    force = message.get("force")
    if force is not None:
        if (
            not isinstance(force, np.ndarray)
            or force.dtype not in (np.float32, np.float64)
            or force.shape != FORCE_SHAPE
        ):
            raise ProtocolError(
                f"force: expected a float32 or float64 array of shape {list(FORCE_SHAPE)} (newtons), "
                f"got {_describe(force)}"
            )
        _check_finite("force", force)
        request.force = np.array(force)
    reset = message.get("reset", False)
    if not isinstance(reset, (bool, np.bool_)):
        raise ProtocolError(f"reset: expected true or false, got {_describe(reset)}")
    request.reset = bool(reset)
    seed = message.get("seed")
    if seed is not None:
        if isinstance(seed, (bool, np.bool_)) or not isinstance(seed, (int, np.integer)):
            raise ProtocolError(f"seed: expected an integer, got {_describe(seed)}")
        if not SEED_RANGE[0] <= int(seed) <= SEED_RANGE[1]:
            raise ProtocolError(f"seed: must be in [0, 2**64), got {int(seed)}")
        request.seed = int(seed)
    if spec.guide is not None:
        _validate_guide(message, spec.guide, request)
    return request


def _validate_guide(message: dict, spec: GuideSpec, request: Request) -> None:
    """A request's ``delay`` and ``prefix`` (see the module) into ``request``, or a ProtocolError naming them."""
    delay, prefix = message.get("delay"), message.get("prefix")
    if delay is None:
        if prefix is not None:
            raise ProtocolError("prefix: needs delay (the control steps its first actions run while the chunk is made)")
        return
    if isinstance(delay, (bool, np.bool_)) or not isinstance(delay, (int, np.integer)):
        raise ProtocolError(f"delay: expected an integer of control steps, got {_describe(delay)}")
    limit = spec.delay_limit
    if not 0 <= int(delay) <= limit:
        raise ProtocolError(
            f"delay: must be in [0, {limit}] control steps (the policy's window of {spec.window} actions less "
            f"act_horizon {spec.act_horizon}), got {int(delay)}"
        )
    request.delay = int(delay)
    if prefix is None:
        return
    if (
        not isinstance(prefix, np.ndarray)
        or prefix.dtype not in (np.float32, np.float64)
        or prefix.ndim != 2
        or prefix.shape[1] != spec.act_dim
        or not 1 <= prefix.shape[0] <= spec.window
    ):
        raise ProtocolError(
            f"prefix: expected a float32 or float64 array of shape [n, {spec.act_dim}] with 1 <= n <= "
            f"{spec.window} (the policy's window), got {_describe(prefix)}"
        )
    _check_finite("prefix", prefix)
    if np.abs(prefix).max() > PREFIX_LIMIT:
        bad = np.argwhere(np.abs(prefix) > PREFIX_LIMIT)[0]
        raise ProtocolError(f"prefix: holds {prefix[tuple(bad)]:.6g} at index {bad.tolist()} (|a| <= {PREFIX_LIMIT:g})")
    if request.delay > prefix.shape[0]:
        raise ProtocolError(f"delay: {request.delay} exceeds the prefix's {prefix.shape[0]} actions")
    request.prefix = np.array(prefix)


__all__ = [
    "DEFAULT_ASSEMBLY_TIMEOUT_S",
    "DEFAULT_IDLE_TIMEOUT_S",
    "DEFAULT_MAX_BUFFERED_BYTES",
    "DEFAULT_MAX_CONNECTIONS",
    "DEFAULT_MAX_MESSAGE_BYTES",
    "DEFAULT_SHUTDOWN_GRACE_S",
    "FORCE_SHAPE",
    "GUIDE_KEYS",
    "PREFIX_LIMIT",
    "GuideSpec",
    "MSGPACK_MAX_DEPTH",
    "SHUTDOWN_CLOSE_S",
    "STATE_LIMIT_STD",
    "OPTIONAL_KEYS",
    "ArraySpec",
    "ProtocolError",
    "Request",
    "RequestSpec",
    "pack_array",
    "packb",
    "unpack_array",
    "unpackb",
    "one_line",
    "validate_request",
]
