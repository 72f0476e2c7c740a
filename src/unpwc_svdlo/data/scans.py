"""Read and write single lidar scans: KITTI ``.bin``, ``.npy``, ``.ply`` and ``.pcd``.

Every reader returns an ``(N, 4)`` float32 array ``x, y, z, reflectance`` in the sensor
frame; a format without reflectance gives 0 in the fourth column. The parsers are plain
numpy. Bad input raises ``ValueError`` whose message starts with the file name and says
what is wrong (``FileNotFoundError`` for a missing file); NaN and inf are refused too,
so nothing silently wrong reaches the model.

Formats:

- ``.bin``: KITTI velodyne, little-endian float32 quadruples, size a multiple of 16.
- ``.npy``: ``(N, 3)`` or ``(N, 4)`` of any real dtype, cast to float32.
- ``.ply``: ``ascii``, ``binary_little_endian`` and ``binary_big_endian``; the ``vertex``
  element's ``x y z`` and optional ``intensity`` / ``reflectance`` / ``scalar_intensity``;
  other scalar properties (of any type) are skipped; list properties only outside it.
- ``.pcd``: ``DATA ascii``, ``binary`` and ``binary_compressed`` (LZF); fields ``x y z``
  and optional ``intensity`` (or ``reflectance``, ``i``); ``SIZE``/``TYPE``/``COUNT``
  honoured.
"""

from __future__ import annotations

import os
import struct
from pathlib import Path

import numpy as np

__all__ = ["SCAN_SUFFIXES", "read_scan", "write_scan"]

SCAN_SUFFIXES = (".bin", ".npy", ".ply", ".pcd")
_INTENSITY = ("intensity", "reflectance", "scalar_intensity", "remission", "i")


def _fail(path, problem: str) -> ValueError:
    return ValueError(f"{path}: {problem}")


def _finish(path, xyz: np.ndarray, refl: np.ndarray | None) -> np.ndarray:
    """Stack to (N, 4) float32 and refuse non-finite values."""
    n = xyz.shape[0]
    out = np.zeros((n, 4), dtype=np.float32)
    with np.errstate(over="ignore", invalid="ignore"):
        out[:, :3] = xyz
        if refl is not None:
            out[:, 3] = refl
    bad = ~np.isfinite(out)
    if bad.any():
        rows = np.flatnonzero(bad.any(axis=1))
        raise _fail(path, f"{rows.size} point(s) hold NaN or inf (or values beyond "
                          f"float32), first at point {int(rows[0])}")
    return out


# ---------------------------------------------------------------------------- .bin / .npy

def _read_bin(path: Path) -> np.ndarray:
    # Read once, straight into the array that is returned (no copy), and checked in one
    # pass: the float64 sum of float32 values cannot overflow, so it is finite exactly when
    # every value is; only a file that fails is looked at again, to say where.
    size = path.stat().st_size
    if size % 16:
        raise _fail(path, f"size {size} bytes is not a multiple of 16 (4 float32 a "
                          "point); the file is truncated or not a KITTI .bin scan")
    pts = np.fromfile(path, dtype="<f4").reshape(-1, 4)
    if pts.size * 4 != size:   # the file changed under us
        raise _fail(path, f"read {pts.size * 4} bytes of {size}")
    if not np.isfinite(pts.sum(dtype=np.float64)):
        return _finish(path, pts[:, :3], pts[:, 3])    # raises, naming the first bad point
    return pts if pts.dtype == np.float32 else pts.astype(np.float32)


def _read_npy(path: Path) -> np.ndarray:
    try:
        arr = np.load(path, allow_pickle=False)
    except Exception as exc:  # numpy raises several kinds for a bad header or short data
        raise _fail(path, f"not a readable .npy array ({exc})") from None
    if not isinstance(arr, np.ndarray):
        raise _fail(path, "holds an archive, not a single array")
    if arr.ndim != 2 or arr.shape[1] not in (3, 4):
        raise _fail(path, f"array of shape {arr.shape}; expected (N, 3) or (N, 4)")
    if arr.dtype.kind not in "fiu":
        raise _fail(path, f"dtype {arr.dtype} is not a real number type")
    return _finish(path, arr[:, :3], arr[:, 3] if arr.shape[1] == 4 else None)


# ----------------------------------------------------------------------------------- .ply

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}


def _parse_table(path, rows, n: int, ncols: int, what: str) -> np.ndarray:
    """The first n text rows of an ASCII body as an (n, ncols) float64 table."""
    if len(rows) < n:
        raise _fail(path, f"truncated: header promises {n} {what}, file holds {len(rows)} rows")
    try:
        vals = np.array([r.split() for r in rows[:n]], dtype=np.float64)
    except ValueError:
        raise _fail(path, f"{what} rows are not all numbers of the declared count") from None
    if n and vals.shape != (n, ncols):
        raise _fail(path, f"{what} rows hold the wrong number of values (expected {ncols})")
    return vals.reshape(n, ncols)


def _read_header(path: Path, raw: bytes, end: bytes, limit: int = 65536) -> tuple[list, int]:
    """Split the text header (up to and including the line ``end``) from ``raw``."""
    lines, pos = [], 0
    while True:
        nl = raw.find(b"\n", pos)
        if nl < 0 or pos > limit:
            raise _fail(path, f"header has no '{end.decode()}' line (truncated or not "
                              "this format)")
        line = raw[pos:nl].rstrip(b"\r").strip()
        pos = nl + 1
        try:
            text = line.decode("ascii")
        except UnicodeDecodeError:
            raise _fail(path, "header holds non-ASCII bytes (corrupt)") from None
        lines.append(text)
        if text == end.decode() or (end == b"DATA" and text.startswith("DATA")):
            return lines, pos


def _read_ply(path: Path) -> np.ndarray:
    raw = path.read_bytes()
    if not raw.startswith(b"ply"):
        raise _fail(path, "does not start with 'ply' (not a PLY file)")
    lines, body = _read_header(path, raw, b"end_header")
    fmt, elements = None, []  # elements: [name, count, [(prop, dtype or None for list)]]
    for text in lines[1:-1]:
        tok = text.split()
        if not tok or tok[0] in ("comment", "obj_info"):
            continue
        try:
            if tok[0] == "format":
                fmt = tok[1]
            elif tok[0] == "element":
                elements.append([tok[1], int(tok[2]), []])
            elif tok[0] == "property":
                if not elements:
                    raise ValueError
                if tok[1] == "list":
                    elements[-1][2].append((tok[4], None))
                else:
                    elements[-1][2].append((tok[2], _PLY_TYPES[tok[1]]))
            else:
                raise ValueError
        except (IndexError, KeyError, ValueError):
            raise _fail(path, f"bad header line {text!r}") from None
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise _fail(path, f"unknown PLY format {fmt!r}")
    names = [e[0] for e in elements]
    if "vertex" not in names:
        raise _fail(path, "no 'vertex' element")
    vi = names.index("vertex")
    _, n, props = elements[vi]
    if n < 0:
        raise _fail(path, f"negative vertex count {n}")
    pnames = [p[0] for p in props]
    for need in "xyz":
        if need not in pnames:
            raise _fail(path, f"vertex element lacks property '{need}'")
    if any(t is None for _, t in props):
        raise _fail(path, "list properties inside the vertex element are not supported")
    refl_name = next((c for c in _INTENSITY if c in pnames), None)

    if fmt == "ascii":
        rows = raw[body:].decode("ascii", errors="replace").splitlines()
        rows = [r for r in rows if r.strip()]
        start = sum(e[1] for e in elements[:vi])
        block = rows[start:start + n]
        vals = _parse_table(path, block, n, len(props), "vertices")
        col = {p: vals[:, k] for k, p in enumerate(pnames)}
    else:
        order = "<" if fmt == "binary_little_endian" else ">"
        offset = body
        for name, count, eprops in elements[:vi]:
            if any(t is None for _, t in eprops):
                raise _fail(path, f"binary element '{name}' before 'vertex' has list "
                                  "properties; not supported")
            offset += count * sum(np.dtype(t).itemsize for _, t in eprops)
        dt = np.dtype([(p, order + t) for p, t in props])
        need = offset + n * dt.itemsize
        if len(raw) < need:
            raise _fail(path, f"truncated: {n} vertices need {need} bytes, file has "
                              f"{len(raw)}")
        if vi == len(elements) - 1 and len(raw) > need:
            raise _fail(path, f"{len(raw) - need} bytes after the last vertex (the "
                              "header's vertex count does not match the data)")
        rec = np.frombuffer(raw, dtype=dt, count=n, offset=offset)
        col = {p: rec[p] for p in pnames}
    xyz = np.stack([col["x"], col["y"], col["z"]], axis=1).astype(np.float64)
    return _finish(path, xyz, None if refl_name is None else col[refl_name])


# ----------------------------------------------------------------------------------- .pcd

def lzf_decompress(data: bytes, expected: int) -> bytes:
    """Decompress an LZF stream (the liblzf format PCL uses) to ``expected`` bytes."""
    out = bytearray()
    i, n = 0, len(data)
    while i < n:
        ctrl = data[i]
        i += 1
        if ctrl < 32:  # literal run of ctrl + 1 bytes
            run = ctrl + 1
            if i + run > n:
                raise ValueError("literal run past the end of the data")
            out += data[i:i + run]
            i += run
        else:  # back reference
            length = ctrl >> 5
            if length == 7:
                if i >= n:
                    raise ValueError("back reference cut off")
                length += data[i]
                i += 1
            if i >= n:
                raise ValueError("back reference cut off")
            ref = len(out) - ((ctrl & 0x1F) << 8) - data[i] - 1
            i += 1
            if ref < 0:
                raise ValueError("back reference before the start of the output")
            length += 2
            if ref + length <= len(out):  # no overlap: one slice copy
                out += out[ref:ref + length]
            else:  # overlaps what it writes (a repeated pattern): byte by byte
                for _ in range(length):
                    out.append(out[ref])
                    ref += 1
        if len(out) > expected:
            raise ValueError("data decompresses to more than the declared size")
    if len(out) != expected:
        raise ValueError(f"decompressed to {len(out)} bytes, header says {expected}")
    return bytes(out)


def _read_pcd(path: Path) -> np.ndarray:
    raw = path.read_bytes()
    lines, body = _read_header(path, raw, b"DATA")
    head: dict[str, list[str]] = {}
    for text in lines:
        if not text or text.startswith("#"):
            continue
        tok = text.split()
        head[tok[0].upper()] = tok[1:]
    fields = head.get("FIELDS")
    if not fields:
        raise _fail(path, "PCD header lacks FIELDS")
    try:
        sizes = [int(s) for s in head.get("SIZE", ["4"] * len(fields))]
        types = [t.upper() for t in head.get("TYPE", ["F"] * len(fields))]
        counts = [int(c) for c in head.get("COUNT", ["1"] * len(fields))]
        width = int(head.get("WIDTH", ["0"])[0])
        height = int(head.get("HEIGHT", ["1"])[0])
        npts = int(head["POINTS"][0]) if "POINTS" in head else width * height
    except (ValueError, IndexError):
        raise _fail(path, "PCD header has non-integer SIZE/COUNT/WIDTH/HEIGHT/POINTS") from None
    if not (len(sizes) == len(types) == len(counts) == len(fields)):
        raise _fail(path, "PCD header: FIELDS, SIZE, TYPE and COUNT differ in length")
    if npts < 0 or width * height != npts:
        raise _fail(path, f"PCD header: WIDTH*HEIGHT = {width * height} but POINTS = {npts}")
    kinds = {"F": "f", "I": "i", "U": "u"}
    dts = []
    for f, s, t, c in zip(fields, sizes, types, counts):
        if t not in kinds or (t == "F" and s not in (4, 8)) or s not in (1, 2, 4, 8) or c < 1:
            raise _fail(path, f"PCD field {f!r}: unsupported SIZE {s} / TYPE {t} / COUNT {c}")
        dts.append(np.dtype(f"<{kinds[t]}{s}"))
    for need in "xyz":
        if need not in fields:
            raise _fail(path, f"PCD lacks field '{need}'")
        if counts[fields.index(need)] != 1:
            raise _fail(path, f"PCD field '{need}' has COUNT != 1")
    refl_name = next((c for c in _INTENSITY if c in fields), None)
    mode = head["DATA"][0].lower() if head.get("DATA") else ""
    # Columns: one numpy array per (field, count element); '_' fields are padding.
    cols: dict[str, np.ndarray] = {}
    if mode == "ascii":
        text = raw[body:].decode("ascii", errors="replace").split("\n")
        rows = [r for r in text if r.strip()]
        if len(rows) > npts:
            raise _fail(path, f"{len(rows) - npts} rows more than POINTS = {npts}")
        vals = _parse_table(path, rows, npts, sum(counts), "points")
        k = 0
        for f, c in zip(fields, counts):
            cols[f] = vals[:, k]
            k += c
    elif mode == "binary":
        dt = np.dtype([(f"f{j}", d, (c,)) for j, (d, c) in enumerate(zip(dts, counts))])
        need = body + npts * dt.itemsize
        if len(raw) < need:
            raise _fail(path, f"truncated: {npts} points need {need} bytes, file has "
                              f"{len(raw)}")
        if len(raw) > need:
            raise _fail(path, f"{len(raw) - need} bytes after the last point (POINTS "
                              "does not match the data)")
        rec = np.frombuffer(raw, dtype=dt, count=npts, offset=body)
        for j, f in enumerate(fields):
            cols[f] = rec[f"f{j}"][:, 0]
    elif mode == "binary_compressed":
        if len(raw) < body + 8:
            raise _fail(path, "truncated: binary_compressed data lacks its size words")
        csize, usize = struct.unpack_from("<II", raw, body)
        comp = raw[body + 8:body + 8 + csize]
        if len(comp) < csize:
            raise _fail(path, f"truncated: compressed block of {csize} bytes, file holds "
                              f"{len(comp)}")
        want = npts * sum(d.itemsize * c for d, c in zip(dts, counts))
        if usize != want:
            raise _fail(path, f"binary_compressed: uncompressed size {usize} does not match "
                              f"{npts} points ({want} bytes)")
        try:
            data = lzf_decompress(comp, usize) if usize else b""
        except ValueError as exc:
            raise _fail(path, f"corrupt LZF data: {exc}") from None
        off = 0
        for f, d, c in zip(fields, dts, counts):  # column-major: a whole field at a time
            arr = np.frombuffer(data, dtype=d, count=npts * c, offset=off).reshape(npts, c)
            cols[f] = arr[:, 0]
            off += npts * c * d.itemsize
    else:
        raise _fail(path, f"PCD DATA {mode!r} is not supported (ascii, binary, "
                          "binary_compressed)")
    xyz = np.stack([cols["x"], cols["y"], cols["z"]], axis=1).astype(np.float64)
    return _finish(path, xyz, None if refl_name is None else cols[refl_name])


_READERS = {".bin": _read_bin, ".npy": _read_npy, ".ply": _read_ply, ".pcd": _read_pcd}


def read_scan(path: str | os.PathLike) -> np.ndarray:
    """Read one scan as an ``(N, 4)`` float32 array ``x, y, z, reflectance``.

    The format follows the suffix (``.bin``, ``.npy``, ``.ply``, ``.pcd``, any case).
    Raises ``FileNotFoundError`` for a missing file and ``ValueError`` naming the file
    and the problem for an unknown suffix, a corrupt or truncated file, or NaN/inf.
    """
    path = Path(path)
    reader = _READERS.get(path.suffix.lower())
    if reader is None:
        raise _fail(path, f"unknown scan format {path.suffix!r} (expected one of "
                          f"{', '.join(SCAN_SUFFIXES)})")
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such scan file")
    return reader(path)


# ------------------------------------------------------------------------------- writing

def write_scan(path: str | os.PathLike, points, ascii: bool = False) -> Path:
    """Write ``points`` ((N, 3) or (N, 4); reflectance 0 when absent) as float32.

    ``.bin`` and ``.npy`` always binary; ``.ply`` binary little endian and ``.pcd``
    ``DATA binary`` unless ``ascii`` is true. Fields ``x y z intensity``. Returns the path.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in _READERS:
        raise _fail(path, f"unknown scan format {path.suffix!r}")
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] not in (3, 4):
        raise ValueError(f"{path}: points of shape {pts.shape}; expected (N, 3) or (N, 4)")
    out = _finish(path, pts[:, :3], pts[:, 3] if pts.shape[1] == 4 else None)
    n = out.shape[0]
    if suffix == ".bin":
        path.write_bytes(out.astype("<f4").tobytes())
    elif suffix == ".npy":
        np.save(path, out)
    elif suffix == ".ply":
        fmt = "ascii" if ascii else "binary_little_endian"
        head = (f"ply\nformat {fmt} 1.0\ncomment written by unpwc_svdlo\nelement vertex {n}\n"
                "property float x\nproperty float y\nproperty float z\n"
                "property float intensity\nend_header\n").encode("ascii")
        body = (_ascii_rows(out) if ascii else out.astype("<f4").tobytes())
        path.write_bytes(head + body)
    else:
        head = ("# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\n"
                "FIELDS x y z intensity\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\n"
                f"WIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\n"
                f"DATA {'ascii' if ascii else 'binary'}\n").encode("ascii")
        body = (_ascii_rows(out) if ascii else out.astype("<f4").tobytes())
        path.write_bytes(head + body)
    return path


def _ascii_rows(pts: np.ndarray) -> bytes:
    # repr of float32 round-trips exactly through float64 parsing and a float32 cast
    return "".join(" ".join(repr(float(v)) for v in row) + "\n"
                   for row in pts).encode("ascii")
