"""The wire codec: arrays in msgpack, JSON and protobuf; refused dtypes; observation validation."""

from __future__ import annotations

import subprocess
import sys

import msgpack
import numpy as np
import pytest

from t2mem_protos import t2mem_pb2 as pb
from t2mem_protos import wire

SPEC = wire.ObservationSpec(cameras=("front", "wrist"), proprio_dim=5)
ARRAYS = [
    np.arange(24, dtype=np.uint8).reshape(2, 3, 4),
    np.linspace(-1, 1, 7, dtype=np.float32),
    np.array(3.5, dtype=np.float64),  # a scalar: shape []
    np.zeros((0, 3), dtype=np.int64),
    np.array([True, False]),
    np.arange(6, dtype=np.float16).reshape(3, 2)[::2],  # not contiguous
]


@pytest.mark.parametrize("arr", ARRAYS, ids=lambda a: f"{a.dtype}{list(a.shape)}")
def test_arrays_round_trip(arr):
    body = {"x": arr, "nested": [{"y": arr}], "n": 1, "s": "t", "b": b"\x00"}
    for back in (wire.unpackb(wire.packb(body)), wire.loads_json(wire.dumps_json({**body, "b": "b"}))):
        for got in (back["x"], back["nested"][0]["y"]):
            assert got.dtype == arr.dtype and got.shape == arr.shape
            np.testing.assert_array_equal(got, arr)
            assert not got.flags.writeable or got.size == 0  # a view of the received bytes
    msg = wire.tensor_to_proto(arr)
    assert (msg.dtype, list(msg.shape)) == (arr.dtype.name, list(arr.shape))
    np.testing.assert_array_equal(wire.tensor_from_proto(msg), arr)
    copied = wire.tensor_from_proto(msg, copy=True)
    np.testing.assert_array_equal(copied, arr)
    assert copied.flags.writeable and (copied.size == 0 or not np.shares_memory(copied, msg.data))


def test_msgpack_array_object_layout():
    arr = np.array([[1, 2]], dtype=np.int16)
    assert wire.array_to_wire(arr) == {
        "__ndarray__": True,
        "dtype": "int16",
        "shape": [1, 2],
        "data": arr.tobytes(),
    }


def test_big_endian_is_sent_little_endian():
    arr = np.arange(3, dtype=">i4")
    obj = wire.array_to_wire(arr)
    assert obj["dtype"] == "int32" and obj["data"] == np.arange(3, dtype="<i4").tobytes()


@pytest.mark.parametrize(
    "value",
    [
        np.array([1 + 2j]),
        np.array([object()], dtype=object),
        np.zeros(2, dtype=[("a", "<f4")]),
        np.zeros(2, dtype="V4"),
        np.array(["a"]),
    ],
    ids=["complex", "object", "structured", "void", "str"],
)
def test_refused_dtypes_name_the_field(value):
    for encode in (wire.packb, wire.dumps_json):
        with pytest.raises(wire.WireError) as err:
            encode({"observation": {"images": {"front": value}}})
        assert err.value.field == "observation.images.front"
        assert "not object, void or complex" in str(err.value)
    with pytest.raises(wire.WireError):
        wire.tensor_to_proto(value, "t")


@pytest.mark.parametrize("dtype", ["complex64", "object", "V8", "<U1", "nonsense"])
def test_refused_dtypes_on_decode(dtype):
    body = {"a": {"__ndarray__": True, "dtype": dtype, "shape": [1], "data": b"\x00" * 8}}
    with pytest.raises(wire.WireError) as err:
        wire.unpackb(wire.packb(body))
    assert err.value.field == "a.dtype"
    with pytest.raises(wire.WireError):
        wire.tensor_from_proto(pb.Tensor(dtype=dtype, shape=[1], data=b"\x00" * 8))


def test_malformed_arrays():
    good = wire.array_to_wire(np.zeros(4, np.float32))
    cases = [
        ({**good, "data": b"\x00" * 15}, "x.data", "16 bytes"),
        ({**good, "shape": [-1]}, "x.shape", "integers in [0, 2147483648)"),
        ({**good, "shape": "4"}, "x.shape", "integers in [0, 2147483648)"),
        ({**good, "shape": [1] * 9}, "x.shape", "at most 8 dimensions"),
        ({**good, "shape": [0, 1 << 40, 1 << 40]}, "x.shape", "integers in [0, 2147483648)"),
        ({**good, "data": "not base64!"}, "x.data", "base64"),
        ({**good, "extra": 1}, "x", "only the keys"),
    ]
    for obj, field, expected in cases:
        with pytest.raises(wire.WireError) as err:
            wire.unpackb(wire.packb({"x": obj}))
        assert err.value.field == field and expected in err.value.expected, (obj, err.value)


def test_undecodable_bodies():
    with pytest.raises(wire.WireError, match="^body: expected one msgpack document"):
        wire.unpackb(b"\xc1")
    with pytest.raises(wire.WireError, match="^body: expected a JSON document"):
        wire.loads_json(b"{")
    with pytest.raises(wire.WireError, match="^body: expected JSON-encodable"):
        wire.dumps_json({"x": float("nan")})


def test_deeply_nested_and_enormous_documents_are_invalid_arguments():
    deep_list: list = []
    for _ in range(wire.MAX_DEPTH + 1):
        deep_list = [deep_list]
    with pytest.raises(wire.WireError, match="nested at most 16 levels"):
        wire.unpackb(msgpack.packb(deep_list))
    with pytest.raises(wire.WireError, match="nested at most 16 levels"):
        wire.loads_json(b"[" * 2000 + b"]" * 2000)  # past the JSON parser's recursion
    with pytest.raises(wire.WireError, match="^body: expected a JSON document of at most 4096 keys"):
        wire.loads_json(b"[" * 100_000 + b"]" * 100_000)  # more values than a document may hold
    with pytest.raises(wire.WireError, match="^body: expected a JSON document"):
        wire.loads_json(b'{"step": ' + b"9" * 5000 + b"}")  # an integer past the digit limit
    assert wire.unpackb(msgpack.packb(deep_list[0][0])) is not None  # 15 levels are fine


def _obs() -> dict:
    rng = np.random.default_rng(0)
    return {
        "images": {c: rng.integers(0, 256, (8, 6, 3), dtype=np.uint8) for c in SPEC.cameras},
        "state": rng.normal(size=5).astype(np.float32),
        "prompt": "pick",
    }


def test_observation_proto_round_trip():
    obs = _obs()
    back = wire.check_observation(wire.observation_from_proto(wire.observation_to_proto(obs)), SPEC)
    assert back["prompt"] == "pick"
    np.testing.assert_array_equal(back["state"], obs["state"])
    for c in SPEC.cameras:
        np.testing.assert_array_equal(back["images"][c], obs["images"][c])


def test_observation_proto_carries_the_image_mask():
    masked = {**_obs(), "image_mask": {"wrist": False}}
    back = wire.check_observation(wire.observation_from_proto(wire.observation_to_proto(masked)), SPEC)
    assert back["image_mask"] == {"wrist": False}
    assert "image_mask" not in wire.observation_from_proto(wire.observation_to_proto(_obs()))
    msg = wire.observation_to_proto(_obs())
    msg.image_mask["top"] = True
    expected = r"^observation.image_mask: expected cameras \['front', 'wrist'\]"
    with pytest.raises(wire.WireError, match=expected):
        wire.check_observation(wire.observation_from_proto(msg), SPEC)


def _mutate(case: str) -> dict:
    obs = _obs()
    if case == "unknown camera":
        obs["images"]["top"] = obs["images"]["front"]
    elif case == "missing camera":
        del obs["images"]["wrist"]
    elif case == "image dtype":
        obs["images"]["front"] = obs["images"]["front"].astype(np.int16)
    elif case == "image channels":
        obs["images"]["front"] = obs["images"]["front"][..., :2]
    elif case == "empty image":
        obs["images"]["front"] = np.zeros((0, 4, 3), np.uint8)
    elif case == "state shape":
        obs["state"] = np.zeros((5, 1), np.float32)
    elif case == "state dtype":
        obs["state"] = obs["state"].astype(np.float64)
    elif case == "state inf":
        obs["state"][4] = np.inf
    elif case == "prompt type":
        obs["prompt"] = 3
    elif case == "unknown key":
        obs["depth"] = 1
    return obs


@pytest.mark.parametrize(
    ("case", "field", "detail"),
    [
        ("unknown camera", "observation.images", "unknown camera(s) ['top']"),
        ("missing camera", "observation.images", "missing ['wrist']"),
        ("image dtype", "observation.images.front", "int16"),
        ("image channels", "observation.images.front", "[8, 6, 2]"),
        ("empty image", "observation.images.front", "[0, 4, 3]"),
        ("state shape", "observation.state", "[5, 1]"),
        ("state dtype", "observation.state", "float64"),
        ("state inf", "observation.state", "at index 4"),
        ("prompt type", "observation.prompt", "int"),
        ("unknown key", "observation", "['depth']"),
    ],
)
def test_check_observation_names_the_field(case, field, detail):
    with pytest.raises(wire.WireError) as err:
        wire.check_observation(_mutate(case), SPEC)
    assert err.value.field == field
    assert detail in str(err.value)


def test_missing_state_in_proto():
    msg = wire.observation_to_proto(_obs())
    msg.ClearField("state")
    with pytest.raises(wire.WireError, match="^observation.state: expected a float32 tensor"):
        wire.observation_from_proto(msg)


def test_spec_from_metadata():
    meta = pb.MetadataResponse(
        proprio_dim=5, cameras=[pb.CameraSpec(name="front"), pb.CameraSpec(name="wrist")]
    )
    assert wire.ObservationSpec.from_metadata(meta) == SPEC
    as_dict = {"proprio_dim": 5, "cameras": [{"name": "front"}, {"name": "wrist"}]}
    assert wire.ObservationSpec.from_metadata(as_dict) == SPEC


def test_importing_the_client_never_imports_torch():
    code = (
        "import sys, t2mem_client, t2mem_protos.wire; assert 'torch' not in sys.modules, 'torch was imported'"
    )
    subprocess.run([sys.executable, "-c", code], check=True)
