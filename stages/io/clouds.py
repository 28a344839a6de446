"""Point cloud frame files: KITTI .bin, .npy, PCD (ascii, binary, binary_compressed) and PLY (ascii, binary).

Every decoder checks sizes and counts against the header before allocating, and returns finite float32
(M, 3) points or raises DatasetError naming the file."""
from __future__ import annotations

import os
import struct
from pathlib import Path

import numpy as np

from schemas.errors import DatasetError

MAX_POINTS = 20_000_000  # per frame: a header claiming more is rejected before anything is allocated
MAX_HEADER_LINES = 200  # PCD / PLY headers are a handful of lines


def _check_bin_size(path: Path, size: int) -> None:
    if size % 16:
        raise DatasetError(f"size {size} bytes is not a multiple of 16 (float32 x,y,z,intensity records)",
                           where=path)
    if size // 16 > MAX_POINTS:
        raise DatasetError(f"{size // 16} points exceeds the limit of {MAX_POINTS} per frame", where=path)


def read_cloud(path: Path) -> np.ndarray:
    suffix = path.suffix.lower()
    if suffix == ".bin":
        _check_bin_size(path, path.stat().st_size)
        pts = np.fromfile(path, dtype="<f4").reshape(-1, 4)[:, :3]
    elif suffix == ".npy":
        pts = _read_npy(path)
    elif suffix == ".pcd":
        pts = _read_pcd(path)
    elif suffix == ".ply":
        pts = _read_ply(path)
    else:
        raise DatasetError(f"unsupported scan format {suffix!r}", where=path)
    return _finite_xyz(pts, path)


def _finite_xyz(pts: np.ndarray, path: Path) -> np.ndarray:
    pts = np.asarray(pts)
    if pts.dtype.kind == "f" and not np.all(np.isfinite(pts)):
        bad = int((~np.isfinite(pts).all(axis=1)).sum())
        raise DatasetError(f"{bad} point(s) with NaN or infinite coordinates", where=path)
    with np.errstate(over="ignore"):
        out = np.ascontiguousarray(pts, dtype=np.float32)
    if not np.all(np.isfinite(out)):
        raise DatasetError("coordinates beyond the float32 range", where=path)
    return out


def _check_count(count: int, path: Path) -> None:
    if count > MAX_POINTS:
        raise DatasetError(f"declares {count} points, over the limit of {MAX_POINTS} per frame", where=path)


def _read_npy(path: Path) -> np.ndarray:
    fmt = np.lib.format
    with open(path, "rb") as f:
        try:
            version = fmt.read_magic(f)
            if version == (1, 0):
                shape, fortran, dtype = fmt.read_array_header_1_0(f)
            elif version == (2, 0):
                shape, fortran, dtype = fmt.read_array_header_2_0(f)
            else:
                raise DatasetError(f"unsupported .npy format version {version}", where=path)
        except DatasetError:
            raise
        except Exception as e:
            raise DatasetError(f"not a valid .npy file ({e})", where=path) from None
        offset = f.tell()
    if dtype.hasobject:
        raise DatasetError("holds pickled Python objects; refused (save a plain float array)", where=path)
    if dtype.kind != "f" or dtype.fields is not None or dtype.subdtype is not None:
        raise DatasetError(f"dtype {dtype} is not a float type", where=path)
    if len(shape) != 2 or shape[1] not in (3, 4):
        raise DatasetError(f"shape {shape}: expected (M, 3) or (M, 4)", where=path)
    _check_count(shape[0], path)
    if path.stat().st_size - offset < shape[0] * shape[1] * dtype.itemsize:
        raise DatasetError("truncated .npy file", where=path)
    # the header is checked: read the data directly (np.load would parse the header again)
    arr = np.fromfile(path, dtype=dtype, count=shape[0] * shape[1], offset=offset)
    return arr.reshape(shape, order="F" if fortran else "C")[:, :3]


_PCD_TYPES = {("F", 4): "f4", ("F", 8): "f8", ("I", 1): "i1", ("I", 2): "i2", ("I", 4): "i4", ("I", 8): "i8",
              ("U", 1): "u1", ("U", 2): "u2", ("U", 4): "u4", ("U", 8): "u8"}


def _header_lines(f, path: Path, last_key: bytes) -> list[str]:
    """Read text header lines up to and including the one starting with `last_key`."""
    lines = []
    for _ in range(MAX_HEADER_LINES):
        raw = f.readline(4096)
        if not raw:
            raise DatasetError("file ends inside the header", where=path)
        try:
            line = raw.decode("ascii").strip()
        except UnicodeDecodeError:
            raise DatasetError("header is not ASCII text", where=path) from None
        lines.append(line)
        if line.split(maxsplit=1)[:1] == [last_key.decode()]:
            return lines
    raise DatasetError(f"no {last_key.decode()} line within {MAX_HEADER_LINES} header lines", where=path)


def _int(text: str, what: str, path: Path, minimum: int = 0) -> int:
    try:
        v = int(text)
    except ValueError:
        raise DatasetError(f"header {what}: {text!r} is not an integer", where=path) from None
    if v < minimum:
        raise DatasetError(f"header {what}: {v} below {minimum}", where=path)
    return v


def _unique_names(names: list[str]) -> list[str]:
    out, seen = [], {}
    for n in names:
        k = seen.get(n, 0)
        seen[n] = k + 1
        out.append(n if k == 0 else f"{n}__{k}")
    return out


def _read_pcd(path: Path) -> np.ndarray:
    with open(path, "rb") as f:
        header = {}
        for line in _header_lines(f, path, b"DATA"):
            if not line or line.startswith("#"):
                continue
            key, *vals = line.split()
            header[key.upper()] = vals
        data_offset = f.tell()
        fields = header.get("FIELDS")
        if not fields:
            raise DatasetError("header has no FIELDS", where=path)
        if not {"x", "y", "z"} <= set(fields):
            raise DatasetError(f"FIELDS {' '.join(fields)} lack x, y, z", where=path)
        sizes = [_int(s, "SIZE", path, 1) for s in header.get("SIZE", [])]
        types = [t.upper() for t in header.get("TYPE", [])]
        counts = [_int(c, "COUNT", path, 1) for c in header.get("COUNT", ["1"] * len(fields))]
        if not len(sizes) == len(types) == len(counts) == len(fields):
            raise DatasetError("FIELDS, SIZE, TYPE and COUNT differ in length", where=path)
        if header.get("POINTS"):
            points = _int(header["POINTS"][0], "POINTS", path)
        elif header.get("WIDTH"):
            points = _int(header["WIDTH"][0], "WIDTH", path) * _int((header.get("HEIGHT") or ["1"])[0],
                                                                   "HEIGHT", path)
        else:
            raise DatasetError("header has neither POINTS nor WIDTH", where=path)
        _check_count(points, path)
        mode = header["DATA"][0].lower() if header["DATA"] else ""
        names = _unique_names(fields)
        for axis in "xyz":
            if counts[fields.index(axis)] != 1:
                raise DatasetError(f"field {axis} has COUNT != 1", where=path)
        for t, s in zip(types, sizes):
            if (t, s) not in _PCD_TYPES:
                raise DatasetError(f"unsupported field TYPE {t} SIZE {s}", where=path)
        if mode == "ascii":
            return _pcd_ascii(f.read(), names, counts, points, path)
        if mode == "binary":
            dtype = np.dtype([(n, "<" + _PCD_TYPES[(t, s)], (c,) if c > 1 else ())
                              for n, t, s, c in zip(names, types, sizes, counts)])
            need = points * dtype.itemsize
            data = f.read(need)
            if len(data) < need:
                raise DatasetError(f"truncated binary data: {len(data)} of {need} bytes", where=path)
            rec = np.frombuffer(data, dtype=dtype, count=points)
            return np.stack([rec["x"], rec["y"], rec["z"]], axis=1)
        if mode == "binary_compressed":
            return _pcd_compressed(path, data_offset, points)
        raise DatasetError(f"unknown DATA mode {mode!r} (ascii, binary, binary_compressed)", where=path)


def _pcd_ascii(body: bytes, names: list[str], counts: list[int], points: int, path: Path) -> np.ndarray:
    per_point = sum(counts)
    try:
        text = body.decode("ascii")
    except UnicodeDecodeError:
        raise DatasetError("ascii DATA holds non-ASCII bytes", where=path) from None
    tokens = text.split()
    try:
        vals = np.array(tokens, dtype=np.float64) if tokens else np.zeros(0)
    except ValueError:
        vals = None
    if vals is None or len(tokens) != points * per_point:
        # find the first line at fault to tell the user where
        rows = [ln for ln in text.splitlines() if ln.strip()]
        for k, ln in enumerate(rows[:points]):
            parts = ln.split()
            try:
                ok = len(parts) == per_point and bool([float(p) for p in parts])
            except ValueError:
                ok = False
            if not ok:
                raise DatasetError(f"ascii DATA point {k}: expected {per_point} numbers: {ln[:80]!r}", where=path)
        raise DatasetError(f"ascii DATA holds {len(rows)} rows for {points} POINTS", where=path)
    vals = vals.reshape(points, per_point)
    offsets = np.concatenate([[0], np.cumsum(counts)])
    cols = [offsets[names.index(a)] for a in "xyz"]
    return vals[:, cols]


def _pcd_compressed(path: Path, data_offset: int, points: int) -> np.ndarray:
    """binary_compressed (LZF) PCD: decoded by open3d, after checking the sizes it declares."""
    with open(path, "rb") as f:
        f.seek(data_offset)
        head = f.read(8)
    if len(head) < 8:
        raise DatasetError("truncated binary_compressed data", where=path)
    _, raw_size = struct.unpack("<II", head)
    if raw_size > MAX_POINTS * 64:
        raise DatasetError(f"declares {raw_size} uncompressed bytes, over the limit", where=path)
    import open3d as o3d

    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        cloud = o3d.io.read_point_cloud(str(path), format="pcd", remove_nan_points=False,
                                        remove_infinite_points=False)
    pts = np.asarray(cloud.points, dtype=np.float64)
    if len(pts) != points:
        raise DatasetError(f"binary_compressed data decoded to {len(pts)} of {points} points", where=path)
    return pts


_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
              "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
              "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}


def _read_ply(path: Path) -> np.ndarray:
    with open(path, "rb") as f:
        if f.readline(16).strip() != b"ply":
            raise DatasetError("not a PLY file (first line must be 'ply')", where=path)
        fmt = None
        elements: list[tuple[str, int, list[tuple[str, str | None]]]] = []  # name, count, [(prop, type|None=list)]
        for line in _header_lines(f, path, b"end_header")[:-1]:
            parts = line.split()
            if not parts or parts[0] in ("comment", "obj_info"):
                continue
            if parts[0] == "format" and len(parts) >= 2:
                fmt = parts[1]
            elif parts[0] == "element" and len(parts) == 3:
                elements.append((parts[1], _int(parts[2], f"element {parts[1]}", path), []))
            elif parts[0] == "property" and elements and len(parts) == 3:
                if parts[1] not in _PLY_TYPES:
                    raise DatasetError(f"unknown property type {parts[1]!r}", where=path)
                elements[-1][2].append((parts[2], _PLY_TYPES[parts[1]]))
            elif parts[0] == "property" and elements and len(parts) == 5 and parts[1] == "list":
                elements[-1][2].append((parts[4], None))
            else:
                raise DatasetError(f"bad header line {line[:60]!r}", where=path)
        endian = {"ascii": None, "binary_little_endian": "<", "binary_big_endian": ">"}
        if fmt not in endian:
            raise DatasetError(f"unknown PLY format {fmt!r}", where=path)
        names = [e[0] for e in elements]
        if "vertex" not in names:
            raise DatasetError("no vertex element", where=path)
        vi = names.index("vertex")
        _, count, props = elements[vi]
        _check_count(count, path)
        prop_names = [p for p, _ in props]
        if not {"x", "y", "z"} <= set(prop_names):
            raise DatasetError("vertex element lacks x, y, z properties", where=path)
        if any(t is None for _, t in props):
            raise DatasetError("list properties in the vertex element are not supported", where=path)
        if fmt == "ascii":
            skip_rows = sum(e[1] for e in elements[:vi])
            return _ply_ascii(f.read(), skip_rows, count, prop_names, path)
        order = endian[fmt]
        skip = 0
        for ename, ecount, eprops in elements[:vi]:
            if any(t is None for _, t in eprops):
                raise DatasetError(f"element {ename!r} with list properties before vertex: unsupported",
                                   where=path)
            _check_count(ecount, path)
            skip += ecount * sum(np.dtype(t).itemsize for _, t in eprops)
        dtype = np.dtype([(n, order + t) for n, t in zip(_unique_names(prop_names), (t for _, t in props))])
        f.seek(skip, os.SEEK_CUR)
        need = count * dtype.itemsize
        data = f.read(need)
        if len(data) < need:
            raise DatasetError(f"truncated vertex data: {len(data)} of {need} bytes", where=path)
        rec = np.frombuffer(data, dtype=dtype, count=count)
        return np.stack([rec["x"], rec["y"], rec["z"]], axis=1)


def _ply_ascii(body: bytes, skip_rows: int, count: int, prop_names: list[str], path: Path) -> np.ndarray:
    try:
        rows = body.decode("ascii").splitlines()
    except UnicodeDecodeError:
        raise DatasetError("ascii body holds non-ASCII bytes", where=path) from None
    rows = [r for r in rows if r.strip()][skip_rows: skip_rows + count]
    if len(rows) < count:
        raise DatasetError(f"{len(rows)} vertex rows for {count} declared", where=path)
    cols = [prop_names.index(a) for a in "xyz"]
    out = np.empty((count, 3), dtype=np.float64)
    for k, r in enumerate(rows):
        parts = r.split()
        if len(parts) != len(prop_names):
            raise DatasetError(f"vertex {k}: expected {len(prop_names)} values, found {len(parts)}", where=path)
        try:
            out[k] = [float(parts[c]) for c in cols]
        except ValueError:
            raise DatasetError(f"vertex {k}: not a number", where=path) from None
    return out
