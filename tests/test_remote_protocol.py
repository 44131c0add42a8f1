"""The msgpack-numpy wire format (byte-compatible with openpi-client) and the observation mappings."""
import msgpack
import numpy as np
import pytest

from vla_bench.adapters.common import resize_image
from vla_bench.adapters.remote import protocol as P
from vla_bench.types import Observation, VlaBenchError

try:
    from openpi_client import image_tools as op_image_tools
    from openpi_client import msgpack_numpy as op_msgpack
except ImportError:  # pragma: no cover - CI installs it (pip install --no-deps openpi-client)
    op_msgpack = op_image_tools = None

needs_openpi = pytest.mark.skipif(op_msgpack is None, reason="openpi-client is not installed "
                                  "(pip install --no-deps openpi-client==0.1.2)")


def _sample():
    rng = np.random.default_rng(0)
    return {
        "observation/image": rng.integers(0, 255, (224, 224, 3), dtype=np.uint8),
        "observation/state": rng.normal(size=8),
        "f32": rng.normal(size=(2, 3)).astype(np.float32),
        "i16_big_endian": np.arange(6, dtype=">i2").reshape(3, 2),
        "bools": np.array([True, False]),
        "empty": np.zeros((0, 7)),
        "strided": np.arange(20.0).reshape(4, 5)[:, ::2],
        "scalar_f": np.float32(1.5),
        "scalar_i": np.int64(-3),
        "nested": {"list": [np.uint8(7), "text", None], "deep": {"a": np.ones(3, np.int8)}},
        "prompt": "pick up the black bowl",
    }


def _assert_same(a, b):
    if isinstance(a, dict):
        assert set(a) == set(b)
        for k in a:
            _assert_same(a[k], b[k])
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b)
        for x, y in zip(a, b):
            _assert_same(x, y)
    elif isinstance(a, (np.ndarray, np.generic)):
        assert type(b) is type(a) or isinstance(b, np.ndarray)
        assert b.dtype == a.dtype and np.shape(b) == np.shape(a)
        np.testing.assert_array_equal(a, b)
    else:
        assert a == b


def test_round_trip_keeps_dtype_shape_and_values():
    data = _sample()
    out = P.unpackb(P.packb(data))
    _assert_same(data, out)
    assert isinstance(out["scalar_f"], np.float32) and isinstance(out["scalar_i"], np.int64)


def test_array_map_layout_is_openpi_s():
    raw = msgpack.unpackb(P.packb(np.arange(3, dtype="<u2")))
    assert list(raw) == [b"__ndarray__", b"data", b"dtype", b"shape"]
    assert raw[b"dtype"] == "<u2" and raw[b"shape"] == [3] and raw[b"data"] == b"\x00\x00\x01\x00\x02\x00"
    raw = msgpack.unpackb(P.packb(np.float32(2.0)))
    assert list(raw) == [b"__npgeneric__", b"data", b"dtype"] and raw[b"data"] == 2.0
    # np.float64 subclasses Python float, so msgpack (and openpi) send it as a plain float
    assert msgpack.unpackb(P.packb(np.float64(2.5))) == 2.5


@needs_openpi
def test_bytes_identical_to_openpi_client_packer():
    data = _sample()
    ours = P.packb(data)
    assert ours == op_msgpack.packb(data)
    assert ours == op_msgpack.Packer().pack(data) == P.Packer().pack(data)
    _assert_same(op_msgpack.unpackb(ours), P.unpackb(op_msgpack.packb(data)))


@pytest.mark.parametrize("value", [np.array([object()]), np.zeros(2, dtype="V4"), np.zeros(2, np.complex64),
                                   np.complex128(1j)])
def test_refused_dtypes_on_encode(value):
    with pytest.raises(ValueError, match="Unsupported dtype"):
        P.packb({"x": value})


@pytest.mark.parametrize("dtype", ["|O", "|V8", "<c16"])
def test_refused_dtypes_on_decode(dtype):
    frame = msgpack.packb({b"__ndarray__": True, b"data": b"\0" * 16, b"dtype": dtype, b"shape": [1]})
    with pytest.raises(P.ProtocolError, match="refused"):
        P.unpackb(frame)


def test_malformed_frames_are_protocol_errors():
    with pytest.raises(P.ProtocolError, match="do not fill"):
        P.unpackb(msgpack.packb({b"__ndarray__": True, b"data": b"\0" * 5, b"dtype": "<f8", b"shape": [1]}))
    with pytest.raises(P.ProtocolError, match="not valid msgpack"):
        P.unpackb(b"\xc1\xff\x00")
    with pytest.raises(P.ProtocolError, match="malformed array map"):
        P.unpackb(msgpack.packb({b"__ndarray__": True, b"dtype": "<f8"}))


def test_openpi_layout_becomes_observation():
    img = np.full((224, 224, 3), 9, np.uint8)
    msg = {"observation/image": img, "observation/wrist_image": img + 1, "observation/state": np.arange(8.0),
           "observation/joint_position": np.ones(7), "prompt": "open the drawer"}
    obs = P.observation_from_wire(P.unpackb(P.packb(msg)))
    assert set(obs.images) == {"agentview", "robot0_eye_in_hand"}
    assert obs.images["robot0_eye_in_hand"][0, 0, 0] == 10 and obs.images["agentview"].flags.writeable
    np.testing.assert_array_equal(obs.proprio, np.arange(8.0))
    assert obs.instruction == "open the drawer" and obs.state["joint_position"].shape == (7,)
    custom = P.observation_from_wire(msg, {"observation/image": "images/rgb_static", "prompt": "instruction"})
    assert "rgb_static" in custom.images and "wrist_image" in custom.images and "state" in custom.state


def test_native_layout_round_trips_an_observation():
    obs = Observation(images={"top": np.zeros((4, 5, 3), np.uint8)}, proprio=np.array([1.0, 2.0]),
                      instruction="go left", state={"scene_obs": np.arange(3.0)},
                      depth={"top": np.ones((4, 5), np.float32)}, subtask="left", subtask_index=2, step=17)
    msg = {"images": obs.images, "proprio": obs.proprio, "instruction": obs.instruction, "state": obs.state,
           "depth": obs.depth, "subtask": obs.subtask, "subtask_index": 2, "step": 17}
    back = P.observation_from_wire(P.unpackb(P.packb(msg)))
    assert back.subtask == "left" and back.subtask_index == 2 and back.step == 17
    np.testing.assert_array_equal(back.depth["top"], obs.depth["top"])
    np.testing.assert_array_equal(back.state["scene_obs"], obs.state["scene_obs"])


@pytest.mark.parametrize("msg, match", [
    ({"observation/image": np.zeros((224, 224), np.uint8)}, "uint8 \\(H, W, 3\\)"),
    ({"observation/image": np.zeros((8, 8, 3), np.float32)}, "observation/image"),
    ({"observation/state": np.zeros((2, 4))}, "1-D vector"),
    ({"prompt": 3}, "must be a string"),
    ({"images": {"top": np.zeros((2, 2, 4), np.uint8)}}, "images/top"),
    ({"images": {}, "step": "x"}, "integer"),
    ([1, 2], "must be a map"),
])
def test_wrong_shaped_observations_name_the_key(msg, match):
    with pytest.raises(P.ProtocolError, match=match):
        P.observation_from_wire(msg)


def test_select_source_picks_cameras_by_name_index_and_wrist():
    imgs = {"agentview": np.zeros((2, 2, 3), np.uint8), "robot0_eye_in_hand": np.ones((2, 2, 3), np.uint8)}
    obs = Observation(images=imgs, proprio=np.zeros(3), instruction="x")
    assert P.select_source(obs, "images/@0") is imgs["agentview"]
    assert P.select_source(obs, "images/@wrist") is imgs["robot0_eye_in_hand"]
    assert P.select_source(obs, "images/agentview") is imgs["agentview"]
    with pytest.raises(VlaBenchError, match="none matches"):
        P.select_source(obs, "images/rgb_static")
    with pytest.raises(VlaBenchError, match="not one of"):
        P.select_source(obs, "pixels")


@pytest.mark.parametrize("shape, pad", [((256, 256, 3), True), ((200, 320, 3), True), ((480, 640, 3), True),
                                        ((100, 60, 3), False)])
def test_resize_image_matches_openpi_image_tools(shape, pad):
    img = np.random.default_rng(1).integers(0, 255, shape, dtype=np.uint8)
    ours = resize_image(img, 224, 224, pad=pad)
    assert ours.shape == (224, 224, 3) and ours.dtype == np.uint8
    if pad and shape[0] != shape[1]:  # black bars where the aspect ratio differs
        assert ours[0].max() == 0 or ours[:, 0].max() == 0
    if op_image_tools is not None and pad:
        np.testing.assert_array_equal(ours, op_image_tools.resize_with_pad(img, 224, 224))
