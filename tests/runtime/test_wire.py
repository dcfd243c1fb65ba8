import msgpack
import numpy as np
import pytest

from tvfdit.runtime.wire import WireError, pack, unpack


@pytest.mark.parametrize("dtype", ["uint8", "float32", "float64", "int64", "bool", "float16", "uint16"])
def test_arrays_round_trip_exactly(dtype):
    a = (np.arange(24).reshape(2, 3, 4) % 2 if dtype == "bool" else np.arange(24).reshape(2, 3, 4)).astype(
        dtype
    )
    b = unpack(pack({"x": a, "nested": [a[0], {"y": a[1]}]}))
    for got, want in [(b["x"], a), (b["nested"][0], a[0]), (b["nested"][1]["y"], a[1])]:
        assert got.dtype == want.dtype and got.shape == want.shape and np.array_equal(got, want)


def test_plain_values_and_non_contiguous_arrays():
    a = np.arange(12, dtype=np.float32).reshape(3, 4)[:, ::2]  # a strided view
    msg = unpack(pack({"a": a, "t": (1, 2), "s": "text", "f": np.float32(1.5), "none": None, "b": b"raw"}))
    assert np.array_equal(msg["a"], a) and msg["t"] == [1, 2] and msg["f"] == 1.5 and msg["b"] == b"raw"
    assert unpack(pack(np.zeros((2, 0, 3), np.float32))).shape == (2, 0, 3)
    assert unpack(pack(np.array(3.5))).shape == ()
    big_endian = np.arange(3, dtype=">i4")
    assert unpack(pack(big_endian)).tolist() == [0, 1, 2]  # sent little-endian


def test_refuses_to_encode_objects():
    with pytest.raises(WireError, match="dtype object"):
        pack({"x": np.array([1, "a"], dtype=object)})
    with pytest.raises(WireError, match="type set"):
        pack({1, 2})
    with pytest.raises(WireError, match=r"cannot send the integer 10{30}: msgpack integers"):
        pack({"tick": 10**30})


def fake_array(**changes):
    d = {"__ndarray__": True, "dtype": "<f4", "shape": [2], "data": b"\x00" * 8}
    d.update(changes)
    return msgpack.packb(d, use_bin_type=True)


def test_rejects_malformed_arrays_and_bytes():
    assert unpack(fake_array()).tolist() == [0.0, 0.0]
    with pytest.raises(WireError, match="needs 8 bytes, got 7"):
        unpack(fake_array(data=b"\x00" * 7))
    with pytest.raises(WireError, match="not allowed"):
        unpack(fake_array(dtype="|O"))
    with pytest.raises(WireError, match="not allowed"):
        unpack(fake_array(dtype=">f4"))
    with pytest.raises(WireError, match="malformed array"):
        unpack(fake_array(shape="two"))
    with pytest.raises(WireError, match="not valid msgpack"):
        unpack(b"\xc1")
    with pytest.raises(WireError, match="not valid msgpack"):
        unpack(pack({"a": 1})[:-1])
    with pytest.raises(WireError, match="expected a binary message"):
        unpack("text")
