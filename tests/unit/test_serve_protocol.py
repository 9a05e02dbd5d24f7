"""The wire format is openpi's msgpack_numpy byte for byte, and every malformed request gets a one-line error."""

import math

import msgpack
import numpy as np
import pytest

from fasa.serve.protocol import (
    ArraySpec,
    ProtocolError,
    RequestSpec,
    packb,
    unpackb,
    validate_request,
)

SPEC = RequestSpec(observation={"state": ArraySpec((2, 42), "float32")})
CAMERA = RequestSpec(observation={"state": ArraySpec((2, 42), "float32"), "rgb": ArraySpec((2, 64, 64, 3), "uint8")})


def _message() -> dict:
    return {
        "state": np.arange(84, dtype=np.float32).reshape(2, 42),
        "force": np.array([0.0, 1.5, -2.0, 0.0, 0.0, 3.0]),
        "reset": True,
        "seed": 12345,
    }


def test_packing_is_byte_for_byte_openpis():
    openpi = pytest.importorskip("openpi_client.msgpack_numpy")
    message = {
        "state": np.arange(84, dtype=np.float32).reshape(2, 42),
        "rgb": np.zeros((2, 4, 4, 3), np.uint8),
        "nested": {"a": np.int64(7), "b": [np.float32(1.5), np.arange(3, dtype="<i2")]},
        "reset": True,
    }
    assert packb(message) == openpi.packb(message)
    # and each side reads what the other wrote
    ours = unpackb(openpi.packb(message))
    theirs = openpi.unpackb(packb(message))
    for decoded in (ours, theirs):
        assert np.array_equal(decoded["state"], message["state"]) and decoded["state"].dtype == np.float32
        assert decoded["rgb"].dtype == np.uint8 and decoded["rgb"].shape == (2, 4, 4, 3)
        assert decoded["nested"]["a"] == 7 and type(decoded["nested"]["a"]) is np.int64
        assert type(decoded["nested"]["b"][0]) is np.float32
        assert decoded["nested"]["b"][1].dtype == np.dtype("<i2")


def test_the_array_markers_are_msgpack_bin_keys_as_openpi_writes_them():
    raw = msgpack.unpackb(packb({"x": np.zeros(2, np.float32)}))
    encoded = raw["x"]
    assert encoded[b"__ndarray__"] is True and encoded[b"dtype"] == "<f4" and encoded[b"shape"] == [2]
    # a client that writes the markers as strings (another language's msgpack) is read too
    text_keys = msgpack.packb({"x": {"__ndarray__": True, "data": b"\0" * 8, "dtype": "<f4", "shape": [2]}})
    assert np.array_equal(unpackb(text_keys)["x"], np.zeros(2, np.float32))


@pytest.mark.parametrize("value", [np.array([object()]), np.zeros(2, dtype="V4"), np.zeros(2, np.complex64)])
def test_object_void_and_complex_arrays_are_refused_when_packing(value):
    with pytest.raises(ProtocolError, match="not accepted"):
        packb({"x": value})


@pytest.mark.parametrize("dtype", ["|O", "|V8", "<c8", "<c16", "(2,)<f4"])
def test_object_void_and_complex_arrays_are_refused_when_unpacking(dtype):
    forged = msgpack.packb({"x": {b"__ndarray__": True, b"data": b"\0" * 16, b"dtype": dtype, b"shape": [1]}})
    with pytest.raises(ProtocolError, match="not accepted"):
        unpackb(forged)


@pytest.mark.parametrize(
    ("encoded", "message"),
    [
        ({b"__ndarray__": True, b"data": b"\0" * 7, b"dtype": "<f4", b"shape": [2]}, "needs 8 bytes of data, got 7"),
        ({b"__ndarray__": True, b"data": b"\0" * 8, b"dtype": "<f4", b"shape": [-2]}, "shape must be a list"),
        ({b"__ndarray__": True, b"data": b"\0" * 8, b"dtype": "nonsense", b"shape": [2]}, "unknown dtype"),
        ({b"__ndarray__": True, b"data": "text", b"dtype": "<f4", b"shape": [1]}, "data must be bytes"),
        ({b"__npgeneric__": True, b"data": 300, b"dtype": "|u1"}, r"300 is outside its dtype \|u1's range \[0, 255\]"),
    ],
)
def test_malformed_array_encodings_are_named(encoded, message):
    with pytest.raises(ProtocolError, match=message):
        unpackb(msgpack.packb({"x": encoded}))


@pytest.mark.parametrize("data", [b"\xc1", b"\x92\x01", b"not msgpack at all \xff\xfe", b"", b"\x81\x01\x02"])
def test_bytes_that_are_not_msgpack_are_a_protocol_error(data):
    with pytest.raises(ProtocolError, match="not a msgpack message"):
        unpackb(data)


def test_deep_nesting_is_refused_not_a_crash():
    with pytest.raises(ProtocolError, match="not a msgpack message"):
        unpackb(b"\x91" * 100_000 + b"\xc0")


def _unpack_error(data: bytes) -> str:
    with pytest.raises(ProtocolError) as info:
        unpackb(data)
    text = str(info.value)
    assert "\n" not in text and not text.endswith(": )") and "()" not in text
    return text


def _scalar(data, dtype: str) -> bytes:
    return msgpack.packb({"x": {b"__npgeneric__": True, b"data": data, b"dtype": dtype}})


def _array(shape: list, data: bytes = b"\0" * 4) -> bytes:
    return msgpack.packb({"x": {b"__ndarray__": True, b"data": data, b"dtype": "<f4", b"shape": shape}})


@pytest.mark.parametrize(
    ("data", "expected"),
    [
        # numpy's own text for these runs over 4 lines
        (_scalar(300, "|u1"), "an encoded numpy scalar 300 is outside its dtype |u1's range [0, 255]"),
        (_scalar(-1, "<u8"), "an encoded numpy scalar -1 is outside its dtype <u8's range [0, 18446744073709551615]"),
        (_scalar(1e300, "<f2"), "an encoded numpy scalar 1e+300 does not fit its dtype <f2 (overflow encountered"),
        (_scalar(1, "<M8"), "does not fit its dtype <M8 (Converting an integer to a NumPy datetime requires"),
        # msgpack's own messages for these are empty
        (b"\x91" * 100_000 + b"\xc0", "not a msgpack message: nested deeper than msgpack's limit of 1024"),
        (b"\xc1\xff not msgpack", "not a msgpack message: byte 0xc1 at offset 0 starts no msgpack type"),
        (b"\x92\x01\xc1", "not a msgpack message: byte 0xc1 at offset 2 starts no msgpack type"),
        (b"\x92\x01", "not a msgpack message: the 2 bytes end inside a msgpack value"),
        (b"\x01\x02\x03", "not a msgpack message: 2 bytes follow the first msgpack value"),
        (msgpack.packb({1: 2}), "not a msgpack message: a map key is of type int (keys must be strings)"),
        # a well-formed message holding an array numpy cannot make is not "not msgpack"
        (_array([1] * 65), "an encoded <f4 array of 65 dimensions is not one numpy can make (maximum supported"),
        (_array([2**62, 2**62, 0], b""), "an encoded <f4 array of shape [4611686018427387904, 4611686018427387904, 0]"),
    ],
)
def test_every_unpacking_error_is_one_line_naming_what_is_wrong(data, expected):
    assert expected in _unpack_error(data)


def test_a_state_outside_the_normalizers_range_is_refused_naming_the_dim():
    from fasa.serve.protocol import STATE_LIMIT_STD

    low = np.full(42, -1.0, np.float32)
    high = np.full(42, 1.0, np.float32)
    spec = RequestSpec(observation=SPEC.observation, bounds={"state": (low, high)})
    ok = _message() | {"state": np.full((2, 42), 1.0, np.float32)}
    assert validate_request(ok, spec).observation["state"].max() == 1.0  # the bound itself is inside
    state = np.zeros((2, 42), np.float32)
    state[1, 7] = 3e38
    text = _error(_message() | {"state": state}, spec)
    assert text.startswith("state: holds 3e+38 at index [1, 7], outside [-1, 1]")
    assert f"mean ± {STATE_LIMIT_STD:g} std" in text
    state[1, 7] = -1.0001
    assert "at index [1, 7]" in _error(_message() | {"state": state}, spec)


def test_a_valid_request_is_copied_into_writable_arrays():
    request = validate_request(unpackb(packb(_message())), SPEC)
    assert request.reset is True and request.seed == 12345
    assert request.observation["state"].flags.writeable and request.observation["state"][1, 0] == 42
    assert request.force.dtype == np.float64 and request.force[2] == -2.0
    bare = validate_request({"state": np.zeros((2, 42), np.float32)}, SPEC)
    assert bare.force is None and bare.reset is False and bare.seed is None


def _error(message, spec=SPEC) -> str:
    with pytest.raises(ProtocolError) as info:
        validate_request(message, spec)
    text = str(info.value)
    assert "\n" not in text
    return text


def test_a_request_that_is_not_a_map():
    assert "must be a msgpack map, got list" in _error([1, 2, 3])
    assert "got int" in _error(7)


def test_missing_and_extra_keys_are_named():
    assert "missing key 'state'" in _error({"force": np.zeros(6)})
    message = _message() | {"prompt": "pick the cube"}
    assert "unexpected key 'prompt'" in _error(message)
    assert "missing key 'rgb'" in _error(_message(), CAMERA)
    assert "keys must be strings" in _error({b"state": 1})


@pytest.mark.parametrize(
    ("key", "value", "expected"),
    [
        ("state", np.zeros((2, 41), np.float32), "state: expected a float32 array of shape [2, 42], got float32 array"),
        ("state", np.zeros((2, 42), np.float64), "state: expected a float32 array of shape [2, 42], got float64"),
        ("state", np.zeros((84,), np.float32), "got float32 array of shape [84]"),
        ("state", [[0.0] * 42] * 2, "state: expected a float32 array of shape [2, 42], got list"),
        ("state", np.zeros((2, 42), ">f4"), "state: expected a float32 array"),
        ("force", np.zeros(3), "force: expected a float32 or float64 array of shape [6]"),
        ("force", np.zeros(6, np.int32), "force: expected a float32 or float64 array"),
        ("reset", 1, "reset: expected true or false, got int"),
        ("seed", 1.5, "seed: expected an integer, got float"),
        ("seed", True, "seed: expected an integer, got bool"),
        ("seed", -1, "seed: must be in [0, 2**64)"),
        ("seed", 2**64, "seed: must be in [0, 2**64)"),
    ],
)
def test_wrong_shapes_dtypes_and_types_are_named(key, value, expected):
    assert expected in _error(_message() | {key: value})


def test_camera_frames_must_be_uint8_of_the_policy_size():
    message = _message() | {"rgb": np.zeros((2, 64, 64, 3), np.float32)}
    assert "rgb: expected a uint8 array of shape [2, 64, 64, 3], got float32" in _error(message, CAMERA)
    ok = validate_request(_message() | {"rgb": np.zeros((2, 64, 64, 3), np.uint8)}, CAMERA)
    assert ok.observation["rgb"].shape == (2, 64, 64, 3)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_state_and_force_are_refused_naming_the_index(bad):
    state = np.zeros((2, 42), np.float32)
    state[1, 5] = bad
    assert "state: holds" in (text := _error(_message() | {"state": state})) and "[1, 5]" in text
    force = np.zeros(6)
    force[4] = bad
    assert "force: holds" in (text := _error(_message() | {"force": force})) and "[4]" in text


def test_numpy_scalars_are_accepted_where_python_ones_are():
    request = validate_request(_message() | {"seed": np.uint64(2**64 - 1), "reset": np.bool_(False)}, SPEC)
    assert request.seed == 2**64 - 1 and request.reset is False
