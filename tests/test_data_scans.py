"""Scan readers and writers: round trips for every format, hand-written headers, bad files."""

import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from unpwc_svdlo.data import read_scan, write_scan
from unpwc_svdlo.data.scans import lzf_decompress

FINITE = st.floats(-1e4, 1e4, width=32, allow_nan=False, allow_infinity=False)


def clouds(min_n=0, max_n=40):
    return st.integers(min_n, max_n).flatmap(
        lambda n: arrays(np.float32, (n, 4), elements=FINITE))


@settings(max_examples=25)
@given(pts=clouds(), fmt=st.sampled_from(
    [(".bin", False), (".npy", False), (".ply", False), (".ply", True), (".pcd", False),
     (".pcd", True)]))
def test_round_trip_every_format(tmp_path_factory, pts, fmt):
    suffix, ascii_ = fmt
    path = tmp_path_factory.mktemp("rt") / f"scan{suffix}"
    write_scan(path, pts, ascii=ascii_)
    got = read_scan(path)
    assert got.dtype == np.float32 and got.shape == pts.shape
    np.testing.assert_array_equal(got, pts)


@pytest.mark.parametrize("dtype", [np.float16, np.float32, np.float64])
def test_npy_xyz_any_float_gets_zero_reflectance(tmp_path, dtype):
    xyz = np.array([[1.5, -2.0, 3.25], [0, 0, 1]], dtype=dtype)
    np.save(tmp_path / "a.npy", xyz)
    got = read_scan(tmp_path / "a.npy")
    assert got.dtype == np.float32 and got.shape == (2, 4)
    np.testing.assert_array_equal(got[:, :3], xyz.astype(np.float32))
    np.testing.assert_array_equal(got[:, 3], 0)


def test_write_xyz_only_and_single_point(tmp_path):
    write_scan(tmp_path / "a.bin", np.array([[1.0, 2.0, 3.0]]))
    np.testing.assert_array_equal(read_scan(tmp_path / "a.bin"), [[1, 2, 3, 0]])


def _ply(tmp_path, fmt, body: bytes, props, n, before="", after=""):
    head = f"ply\nformat {fmt} 1.0\ncomment hand written\n{before}element vertex {n}\n"
    head += "".join(f"property {t} {p}\n" for t, p in props) + after + "end_header\n"
    path = tmp_path / "h.ply"
    path.write_bytes(head.encode() + body)
    return path


@pytest.mark.parametrize("order", ["<", ">"])
def test_ply_binary_typed_properties_other_elements(tmp_path, order):
    # vertex after a scalar element, doubles, skipped uchar/short, ushort intensity, then faces
    fmt = "binary_little_endian" if order == "<" else "binary_big_endian"
    props = [("uchar", "red"), ("double", "x"), ("double", "y"), ("short", "nx"),
             ("double", "z"), ("ushort", "scalar_intensity")]
    dt = np.dtype([("r", "u1"), ("x", "f8"), ("y", "f8"), ("n", "i2"), ("z", "f8"),
                   ("i", "u2")]).newbyteorder(order)
    rec = np.zeros(3, dtype=dt)
    rec["x"], rec["y"], rec["z"], rec["i"] = [1, 2, 3], [4, 5, 6], [-7, 8.5, 9], [0, 100, 65535]
    rec["r"], rec["n"] = 200, -3
    pre = struct.pack(order + "ff", 9.0, 9.0)  # one 'camera' element of two floats
    face = struct.pack(order + "Biii", 3, 0, 1, 2)
    path = _ply(tmp_path, fmt, pre + rec.tobytes() + face, props, 3,
                before="element camera 1\nproperty float a\nproperty float b\n",
                after="element face 1\nproperty list uchar int vertex_indices\n")
    got = read_scan(path)
    np.testing.assert_array_equal(got, [[1, 4, -7, 0], [2, 5, 8.5, 100], [3, 6, 9, 65535]])


def test_ply_ascii_without_intensity(tmp_path):
    body = b"1 2 3 7\n4 5 6 8\n3 0 1 2\n"
    path = _ply(tmp_path, "ascii", body, [("float", "x"), ("float", "y"), ("float", "z"),
                                          ("uchar", "alpha")], 2,
                after="element face 1\nproperty list uchar int vertex_indices\n")
    np.testing.assert_array_equal(read_scan(path), [[1, 2, 3, 0], [4, 5, 6, 0]])


def _pcd(tmp_path, fields, sizes, types, counts, n, data, body: bytes, name="h.pcd"):
    head = ("# .PCD v0.7\nVERSION 0.7\n"
            f"FIELDS {' '.join(fields)}\nSIZE {' '.join(map(str, sizes))}\n"
            f"TYPE {' '.join(types)}\nCOUNT {' '.join(map(str, counts))}\n"
            f"WIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {data}\n")
    path = tmp_path / name
    path.write_bytes(head.encode() + body)
    return path


def _pcd_typed_cloud():
    fields = ["x", "y", "z", "normal", "intensity", "_"]
    sizes, types, counts = [8, 8, 4, 4, 1, 1], ["F", "F", "F", "F", "U", "U"], [1, 1, 1, 3, 1, 2]
    dt = np.dtype([("x", "<f8"), ("y", "<f8"), ("z", "<f4"), ("n", "<f4", (3,)),
                   ("i", "u1"), ("pad", "u1", (2,))])
    rec = np.zeros(4, dtype=dt)
    rec["x"], rec["y"] = [1, 2, 3, 4], [0.5, 0, -1, 2]
    rec["z"], rec["i"] = [9, 8, 7, 6], [0, 1, 2, 255]
    rec["n"] = 0.25
    want = np.stack([rec["x"], rec["y"], rec["z"], rec["i"]], axis=1).astype(np.float32)
    return fields, sizes, types, counts, dt, rec, want


def test_pcd_binary_size_type_count(tmp_path):
    fields, sizes, types, counts, _, rec, want = _pcd_typed_cloud()
    path = _pcd(tmp_path, fields, sizes, types, counts, 4, "binary", rec.tobytes())
    np.testing.assert_array_equal(read_scan(path), want)


def test_pcd_ascii_count(tmp_path):
    fields, sizes, types, counts, _, rec, want = _pcd_typed_cloud()
    rows = "".join(f"{r['x']} {r['y']} {r['z']} 0.25 0.25 0.25 {r['i']} 0 0\n" for r in rec)
    path = _pcd(tmp_path, fields, sizes, types, counts, 4, "ascii", rows.encode())
    np.testing.assert_array_equal(read_scan(path), want)


def _lzf_compress(data: bytes) -> bytes:
    """A tiny LZF encoder for the tests: back references to the previous 8 bytes when they
    repeat, literal runs otherwise (valid liblzf output, not an optimal one)."""
    out, lit, i = bytearray(), bytearray(), 0

    def flush():
        while lit:
            chunk = lit[:32]
            out.append(len(chunk) - 1)
            out.extend(chunk)
            del lit[:32]

    while i < len(data):
        dist = 8
        run = 0
        while (i >= dist and i + run < len(data) and run < 264
               and data[i + run] == data[i + run - dist]):
            run += 1
        if run >= 3:
            flush()
            ln, off = run - 2, dist - 1
            if ln < 7:
                out.append((ln << 5) | (off >> 8))
            else:
                out.append((7 << 5) | (off >> 8))
                out.append(ln - 7)
            out.append(off & 0xFF)
            i += run
        else:
            lit.append(data[i])
            i += 1
    flush()
    return bytes(out)


def test_lzf_known_stream():
    # literal "abc", then a reference 3 back of length 5 (overlapping): "abcabcab"
    assert lzf_decompress(b"\x02abc" + bytes([(3 << 5) | 0, 2]), 8) == b"abcabcab"
    data = bytes(range(8)) * 50 + b"tail"
    assert lzf_decompress(_lzf_compress(data), len(data)) == data


def test_pcd_binary_compressed(tmp_path):
    fields, sizes, types, counts, _, rec, want = _pcd_typed_cloud()
    cols = [np.ascontiguousarray(rec[k]).tobytes() for k in ("x", "y", "z", "n", "i", "pad")]
    raw = b"".join(cols)
    comp = _lzf_compress(raw)
    body = struct.pack("<II", len(comp), len(raw)) + comp
    path = _pcd(tmp_path, fields, sizes, types, counts, 4, "binary_compressed", body)
    np.testing.assert_array_equal(read_scan(path), want)
    bad = _pcd(tmp_path, fields, sizes, types, counts, 4, "binary_compressed",
               struct.pack("<II", len(comp), len(raw)) + b"\xff" + comp[1:], name="bad.pcd")
    with pytest.raises(ValueError, match="bad.pcd.*LZF"):
        read_scan(bad)


# ------------------------------------------------------------------------------ bad files

def _good(tmp_path, suffix, n=5, ascii_=False):
    pts = np.arange(n * 4, dtype=np.float32).reshape(n, 4)
    return write_scan(tmp_path / f"good{suffix}", pts, ascii=ascii_)


def test_bin_size_not_multiple_of_16(tmp_path):
    path = tmp_path / "cut.bin"
    path.write_bytes(_good(tmp_path, ".bin").read_bytes()[:-3])
    with pytest.raises(ValueError, match=r"cut\.bin.*multiple of 16"):
        read_scan(path)


@settings(max_examples=40, deadline=None)
@given(n=st.integers(0, 300), seed=st.integers(0, 2**31 - 1),
       bad=st.sampled_from([None, np.nan, np.inf, -np.inf]), huge=st.booleans())
def test_bin_read_equals_the_bytes_and_refuses_exactly_the_non_finite(tmp_path_factory, n, seed,
                                                                      bad, huge):
    """A .bin scan reads as its bytes (little-endian float32 quadruples), writable; it is
    refused exactly when some value (reflectance too) is NaN or inf, also among values as
    large as float32 holds (whose sum overflows float32)."""
    rng = np.random.default_rng(seed)
    pts = rng.normal(0, 30, (n, 4)).astype(np.float32)
    if huge and n:
        pts[rng.random((n, 4)) < 0.5] = np.float32(3.0e38)
    if bad is not None and n:
        pts[rng.integers(n), rng.integers(4)] = bad
    path = tmp_path_factory.mktemp("bin") / "s.bin"
    path.write_bytes(pts.astype("<f4").tobytes())
    if bad is not None and n:
        with pytest.raises(ValueError, match=r"s\.bin.*NaN or inf"):
            read_scan(path)
        return
    got = read_scan(path)
    assert got.dtype == np.float32 and got.shape == (n, 4) and got.flags.writeable
    np.testing.assert_array_equal(got, np.frombuffer(path.read_bytes(), "<f4").reshape(-1, 4))


@pytest.mark.parametrize("suffix,ascii_", [(".bin", False), (".npy", False), (".ply", False),
                                           (".ply", True), (".pcd", False), (".pcd", True)])
@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_nan_inf_rejected(tmp_path, suffix, ascii_, bad):
    pts = np.ones((3, 4), dtype=np.float32)
    good = write_scan(tmp_path / f"x{suffix}", pts, ascii=ascii_)
    path = tmp_path / f"nan{suffix}"
    if suffix == ".npy":
        pts[1, 2] = bad
        np.save(path, pts)
    elif ascii_:
        text = good.read_text().rsplit("\n", 2)
        path.write_text(text[0] + f"\n1 1 {bad} 1\n")
    else:
        raw = bytearray(good.read_bytes())
        raw[-4 * 3:-4 * 2] = struct.pack("<f", bad)  # last point's z
        path.write_bytes(bytes(raw))
    with pytest.raises(ValueError, match=rf"nan{suffix}.*NaN or inf"):
        read_scan(path)


def test_write_refuses_nan(tmp_path):
    with pytest.raises(ValueError, match="NaN"):
        write_scan(tmp_path / "a.bin", np.array([[0, 0, np.nan, 0]]))


@pytest.mark.parametrize("suffix,ascii_", [(".ply", False), (".ply", True), (".pcd", False),
                                           (".pcd", True), (".npy", False)])
def test_truncated(tmp_path, suffix, ascii_):
    raw = _good(tmp_path, suffix, ascii_=ascii_).read_bytes()
    path = tmp_path / f"cut{suffix}"
    cut = raw.rfind(b"\n", 0, len(raw) - 1) + 1 if ascii_ else len(raw) - 6
    path.write_bytes(raw[:cut])
    with pytest.raises(ValueError, match=rf"cut\{suffix}"):
        read_scan(path)


@pytest.mark.parametrize("suffix,garbage", [
    (".ply", b"ply\nformat binary_little_endian 1.0\nelement vertex 2\nproperty float x\n"),
    (".ply", b"ply\nformat binary_little_endian 1.0\nelement vertex 1\nproperty float x\n"
             b"property float y\nend_header\n" + b"\0" * 8),
    (".ply", b"ply\nformat weird 1.0\nelement vertex 0\nend_header\n"),
    (".ply", b"ply\nformat ascii 1.0\nelement vertex 1\nproperty blob x\nend_header\n"),
    (".ply", b"not a ply"),
    (".pcd", b"VERSION 0.7\nFIELDS x y\nSIZE 4 4\nTYPE F F\nCOUNT 1 1\nWIDTH 0\nHEIGHT 1\n"
             b"POINTS 0\nDATA binary\n"),
    (".pcd", b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 2\n"
             b"HEIGHT 1\nPOINTS 3\nDATA binary\n"),
    (".pcd", b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 0\n"
             b"HEIGHT 1\nPOINTS 0\nDATA zipped\n"),
    (".pcd", b"\x89\xff\x00garbage"),
    (".npy", b"\x93NUMPY garbage"),
])
def test_corrupt_headers(tmp_path, suffix, garbage):
    path = tmp_path / f"corrupt{suffix}"
    path.write_bytes(garbage)
    with pytest.raises(ValueError, match=rf"corrupt\{suffix}"):
        read_scan(path)


def test_npy_wrong_shape_and_dtype(tmp_path):
    np.save(tmp_path / "s.npy", np.zeros((4, 5), np.float32))
    with pytest.raises(ValueError, match=r"s\.npy.*shape"):
        read_scan(tmp_path / "s.npy")
    np.save(tmp_path / "c.npy", np.zeros((4, 3), np.complex64))
    with pytest.raises(ValueError, match=r"c\.npy.*dtype"):
        read_scan(tmp_path / "c.npy")


def test_unknown_suffix_and_missing_file(tmp_path):
    (tmp_path / "a.las").write_bytes(b"")
    with pytest.raises(ValueError, match=r"a\.las.*unknown scan format"):
        read_scan(tmp_path / "a.las")
    with pytest.raises(FileNotFoundError, match=r"nope\.bin"):
        read_scan(tmp_path / "nope.bin")
