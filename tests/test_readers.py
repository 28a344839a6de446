"""Dataset readers: every layout and format, every bad input, real shared data, parser fuzzing."""
from __future__ import annotations

import gzip
import math
import os
import struct
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from schemas.errors import DatasetError
from stages.io.clouds import MAX_POINTS
from stages.io.dataset import DatasetSpec, input_manifest, load_frame, open_dataset

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data"
KITTI = SHARED / "kitti00_scans"
CARMEN = SHARED / "carmen"
FUZZ = settings(max_examples=50, deadline=None, database=None,  # no .hypothesis/ folder in the repo
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])


# ---------------------------------------------------------------------------------------- writers

def cloud(m: int = 50, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-20, 20, (m, 3)).astype(np.float32)


def write_bin(path: Path, pts: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    rec = np.concatenate([pts, np.ones((len(pts), 1), np.float32)], axis=1).astype("<f4")
    rec.tofile(path)


def pose_line(x: float, y: float = 0.0, yaw: float = 0.0) -> str:
    c, s = math.cos(yaw), math.sin(yaw)
    return " ".join(map(str, [c, -s, 0, x, s, c, 0, y, 0, 0, 1, 0]))


def pcd_bytes(pts: np.ndarray, mode: str) -> bytes:
    """x y z as F4, plus an unsigned intensity and a 2-wide field around them (layout not just xyz)."""
    n = len(pts)
    head = ("# .PCD v0.7\nVERSION 0.7\nFIELDS x y z intensity normal\nSIZE 4 4 4 1 8\nTYPE F F F U F\n"
            f"COUNT 1 1 1 1 2\nWIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {mode}\n")
    if mode == "ascii":
        body = "".join(f"{x} {y} {z} 7 0.5 0.25\n" for x, y, z in pts.tolist())
        return head.encode() + body.encode()
    dt = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("i", "u1"), ("n", "<f8", (2,))])
    rec = np.zeros(n, dt)
    rec["x"], rec["y"], rec["z"], rec["i"] = pts[:, 0], pts[:, 1], pts[:, 2], 7
    return head.encode() + rec.tobytes()


def ply_bytes(pts: np.ndarray, fmt: str) -> bytes:
    """vertex (double x y z + uchar red) then a face element: the reader must take only the vertices."""
    n = len(pts)
    head = (f"ply\nformat {fmt} 1.0\ncomment test\nelement vertex {n}\nproperty double x\nproperty double y\n"
            "property double z\nproperty uchar red\nelement face 1\nproperty list uchar int vertex_indices\n"
            "end_header\n")
    if fmt == "ascii":
        body = "".join(f"{x} {y} {z} 200\n" for x, y, z in pts.tolist()) + "3 0 1 2\n"
        return head.encode() + body.encode()
    e = "<" if fmt == "binary_little_endian" else ">"
    dt = np.dtype([("x", e + "f8"), ("y", e + "f8"), ("z", e + "f8"), ("r", "u1")])
    rec = np.zeros(n, dt)
    rec["x"], rec["y"], rec["z"], rec["r"] = pts[:, 0], pts[:, 1], pts[:, 2], 200
    return head.encode() + rec.tobytes() + bytes([3]) + struct.pack(e + "iii", 0, 1, 2)


def png_bytes(h: int = 16, w: int = 32, seed: int = 0) -> tuple[bytes, np.ndarray]:
    rgb = np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)
    ok, buf = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    assert ok
    return buf.tobytes(), rgb


def one_scan(tmp: Path, name: str, data: bytes) -> DatasetSpec:
    d = tmp / "ds"
    (d / "scans").mkdir(parents=True, exist_ok=True)
    for old in (d / "scans").iterdir():
        old.unlink()
    (d / "scans" / name).write_bytes(data)
    return open_dataset(d)


def one_image(tmp: Path, name: str, data: bytes) -> DatasetSpec:
    d = tmp / "ds"
    (d / "images").mkdir(parents=True, exist_ok=True)
    for old in (d / "images").iterdir():
        old.unlink()
    (d / "images" / name).write_bytes(data)
    return open_dataset(d)


def assert_valid_frame(spec: DatasetSpec, frame: np.ndarray) -> None:
    if spec.modality == "lidar":
        assert frame.dtype == np.float32 and frame.ndim == 2 and frame.shape[1] == 3
        assert np.isfinite(frame).all()
    else:
        assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3
        assert frame.shape[1] > frame.shape[0]


def raises(fn, *needles: str) -> DatasetError:
    with pytest.raises(DatasetError) as info:
        fn()
    text = str(info.value)
    for needle in needles:
        assert needle in text, text
    return info.value


# ---------------------------------------------------------------------------------------- generic

def test_generic_bin_with_poses_and_timestamps(tmp_path):
    pts = [cloud(40, k) for k in range(3)]
    for k, p in enumerate(pts):
        write_bin(tmp_path / "scans" / f"{k:06d}.bin", p)
    (tmp_path / "poses.txt").write_text("\n".join(pose_line(x, 0, 0.1 * x) for x in range(3)) + "\n")
    (tmp_path / "timestamps.txt").write_text("0.0\n0.1\n0.2\n")
    spec = open_dataset(tmp_path)
    assert (spec.layout, spec.modality, spec.name) == ("generic", "lidar", tmp_path.name)
    assert [f.source for f in spec.frames] == [f"scans/{k:06d}.bin" for k in range(3)]
    assert spec.poses.shape == (3, 4, 4) and spec.poses.dtype == np.float64
    assert spec.poses[2, 0, 3] == 2.0 and math.isclose(math.atan2(spec.poses[2, 1, 0], spec.poses[2, 0, 0]), 0.2)
    np.testing.assert_allclose(spec.timestamps, [0.0, 0.1, 0.2])
    for k in range(3):
        np.testing.assert_array_equal(load_frame(spec, k), pts[k])
    with pytest.raises(IndexError):
        load_frame(spec, 3)


def test_generic_npy_variants(tmp_path):
    d = tmp_path / "scans"
    d.mkdir()
    p = cloud(30)
    np.save(d / "a.npy", p)
    np.save(d / "b.npy", np.concatenate([p, np.ones((30, 1))], axis=1).astype(np.float64))
    np.save(d / "c.npy", np.asfortranarray(p.astype(">f8")))
    spec = open_dataset(tmp_path)
    for k in range(3):
        out = load_frame(spec, k)
        assert out.dtype == np.float32
        np.testing.assert_allclose(out, p, rtol=1e-6)


@pytest.mark.parametrize("mode", ["ascii", "binary"])
def test_generic_pcd_own_parser(tmp_path, mode):
    p = cloud(25)
    spec = one_scan(tmp_path, "s.pcd", pcd_bytes(p, mode))
    np.testing.assert_allclose(load_frame(spec, 0), p, rtol=1e-6)


def test_generic_pcd_binary_compressed_and_open3d_written(tmp_path):
    import open3d as o3d

    p = cloud(60).astype(np.float64)
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))
    d = tmp_path / "scans"
    d.mkdir()
    o3d.io.write_point_cloud(str(d / "a.pcd"), pc, write_ascii=False, compressed=True)
    o3d.io.write_point_cloud(str(d / "b.pcd"), pc, write_ascii=True)
    o3d.io.write_point_cloud(str(d / "c.pcd"), pc, write_ascii=False)
    assert b"binary_compressed" in (d / "a.pcd").read_bytes()[:400]
    spec = open_dataset(tmp_path)
    for k in range(3):
        np.testing.assert_allclose(load_frame(spec, k), p, rtol=1e-5)


@pytest.mark.parametrize("fmt", ["ascii", "binary_little_endian", "binary_big_endian"])
def test_generic_ply_own_parser(tmp_path, fmt):
    p = cloud(20)
    spec = one_scan(tmp_path, "s.ply", ply_bytes(p, fmt))
    np.testing.assert_allclose(load_frame(spec, 0), p, rtol=1e-6)


def test_generic_ply_written_by_open3d(tmp_path):
    import open3d as o3d

    p = cloud(20).astype(np.float64)
    d = tmp_path / "scans"
    d.mkdir()
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))
    o3d.io.write_point_cloud(str(d / "a.ply"), pc, write_ascii=True)
    o3d.io.write_point_cloud(str(d / "b.ply"), pc, write_ascii=False)
    spec = open_dataset(tmp_path)
    for k in range(2):
        np.testing.assert_allclose(load_frame(spec, k), p, atol=1e-4)  # open3d's ascii has 6 digits


def test_generic_images_rgb_order_and_runs(tmp_path):
    png, rgb = png_bytes(16, 32)
    (tmp_path / "images" / "run_a").mkdir(parents=True)
    (tmp_path / "images" / "run_b").mkdir()
    (tmp_path / "images" / "run_a" / "000.png").write_bytes(png)
    (tmp_path / "images" / "run_a" / "001.png").write_bytes(png)
    ok, jpg = cv2.imencode(".jpg", np.full((10, 40, 3), (0, 0, 255), np.uint8))  # BGR red
    (tmp_path / "images" / "run_b" / "000.jpeg").write_bytes(jpg.tobytes())
    (tmp_path / "images" / "run_b" / "notes.txt").write_text("ignored")
    spec = open_dataset(tmp_path)
    assert spec.modality == "panorama" and [f.run for f in spec.frames] == [0, 0, 1]
    assert spec.frames[2].source == "images/run_b/000.jpeg"
    np.testing.assert_array_equal(load_frame(spec, 0), rgb)
    red = load_frame(spec, 2)
    assert red.shape == (10, 40, 3) and red[..., 0].min() > 240 and red[..., 2].max() < 15


def test_generic_scan_runs_sorted_by_name(tmp_path):
    for run in ("b", "a"):
        for k in range(2):
            write_bin(tmp_path / "scans" / run / f"{k}.bin", cloud(5, k))
    spec = open_dataset(tmp_path)
    assert [(f.source, f.run) for f in spec.frames] == [
        ("scans/a/0.bin", 0), ("scans/a/1.bin", 0), ("scans/b/0.bin", 1), ("scans/b/1.bin", 1)]


def test_dataset_toml_overrides_and_sensor(tmp_path):
    write_bin(tmp_path / "lidar" / "0.bin", cloud(5))
    (tmp_path / "gt").mkdir()
    (tmp_path / "gt" / "p.txt").write_text(pose_line(1.0) + "\n")
    (tmp_path / "dataset.toml").write_text(
        '[dataset]\nname = "drive"\nmodality = "lidar"\nscans = "lidar"\nposes = "gt/p.txt"\n'
        '[sensor]\nmodel = "HDL-64E"\nheight_m = 1.73\n')
    (tmp_path / "images").mkdir()  # present, but modality says lidar
    spec = open_dataset(tmp_path)
    assert spec.name == "drive" and spec.frames[0].source == "lidar/0.bin"
    assert spec.sensor == {"model": "HDL-64E", "height_m": 1.73} and spec.poses[0, 0, 3] == 1.0
    names = [m[0] for m in input_manifest(spec)]
    assert names == ["dataset.toml", "gt/p.txt", "lidar/0.bin"]


@pytest.mark.parametrize("toml, needles", [
    ('[dataset]\nmodalty = "lidar"\n', ["dataset.modalty", "did you mean 'modality'"]),
    ('[dataset]\nmodality = "lidr"\n', ["'lidr'", "did you mean 'lidar'"]),
    ('[datset]\nname = "x"\n', ["[datset]", "did you mean 'dataset'"]),
    ('[dataset]\nname = 3\n', ["dataset.name must be"]),
    ('[dataset\nname = "x"\n', ["invalid TOML"]),
    ('[dataset]\nscans = "../elsewhere"\n', ["dataset.scans", "inside the dataset"]),
    ('[dataset]\nscans = "/etc"\n', ["dataset.scans", "inside the dataset"]),
    ('[dataset]\nposes = "missing.txt"\n', ["missing.txt", "not found"]),
])
def test_dataset_toml_errors(tmp_path, toml, needles):
    write_bin(tmp_path / "scans" / "0.bin", cloud(5))
    (tmp_path / "dataset.toml").write_text(toml)
    err = raises(lambda: open_dataset(tmp_path), *needles)
    assert "dataset.toml" in err.where


def test_dataset_toml_symlink_outside_is_rejected(tmp_path):
    outside = tmp_path / "outside"
    write_bin(outside / "0.bin", cloud(5))
    ds = tmp_path / "ds"
    ds.mkdir()
    (ds / "link").symlink_to(outside, target_is_directory=True)
    (ds / "dataset.toml").write_text('[dataset]\nscans = "link"\n')
    raises(lambda: open_dataset(ds), "resolves outside")


def test_modality_inference_needs_toml_when_ambiguous(tmp_path):
    write_bin(tmp_path / "scans" / "0.bin", cloud(5))
    (tmp_path / "images").mkdir()
    (tmp_path / "images" / "0.png").write_bytes(png_bytes()[0])
    raises(lambda: open_dataset(tmp_path), "modality")
    (tmp_path / "dataset.toml").write_text('[dataset]\nmodality = "panorama"\n')
    assert open_dataset(tmp_path).modality == "panorama"


# ---------------------------------------------------------------------------------------- bad input

def test_bad_dataset_folders(tmp_path):
    raises(lambda: open_dataset(tmp_path / "nope"), "does not exist")
    raises(lambda: open_dataset(tmp_path), "empty")
    (tmp_path / "readme.md").write_text("hi")
    raises(lambda: open_dataset(tmp_path), "unknown dataset layout", "readme.md")
    (tmp_path / "scans").mkdir()
    (tmp_path / "scans" / "x.txt").write_text("1 2 3")
    raises(lambda: open_dataset(tmp_path), "no frame files", ".txt")
    write_bin(tmp_path / "scans" / "run0" / "0.bin", cloud(3))
    write_bin(tmp_path / "scans" / "0.bin", cloud(3))
    raises(lambda: open_dataset(tmp_path), "mixes frame files and run subfolders")


def test_bad_bin_size(tmp_path):
    # listed at open (so on_bad_frame = skip can drop it), refused when read
    err = raises(lambda: load_frame(one_scan(tmp_path, "0.bin", b"\0" * 20), 0), "not a multiple of 16")
    assert err.where.endswith("0.bin")


@pytest.mark.parametrize("arr, needle", [
    (np.zeros((5, 2), np.float32), "expected (M, 3)"),
    (np.zeros((5, 3, 1), np.float32), "expected (M, 3)"),
    (np.zeros((5, 3), np.int32), "not a float"),
    (np.array([{"a": 1}], dtype=object), "pickled"),
    (np.array([[0, 0, np.nan]], np.float32), "NaN or infinite"),
])
def test_bad_npy(tmp_path, arr, needle):
    path = tmp_path / "a.npy"
    np.save(path, arr, allow_pickle=True)
    spec = one_scan(tmp_path, "a.npy", path.read_bytes())
    raises(lambda: load_frame(spec, 0), needle, "a.npy")


def test_npy_huge_or_truncated_header_does_not_allocate(tmp_path):
    import io

    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": "<f4", "fortran_order": False, "shape": (10**12, 3)})
    spec = one_scan(tmp_path, "a.npy", buf.getvalue())
    raises(lambda: load_frame(spec, 0), "over the limit")
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": "<f4", "fortran_order": False, "shape": (1000, 3)})
    spec = one_scan(tmp_path, "a.npy", buf.getvalue() + b"\0" * 100)
    raises(lambda: load_frame(spec, 0), "truncated")


def test_nan_points_rejected_in_every_format(tmp_path):
    p = cloud(4)
    p[2, 1] = np.inf
    rec = np.concatenate([p, np.zeros((4, 1), np.float32)], axis=1)
    for name, data in [("a.bin", rec.tobytes()), ("a.pcd", pcd_bytes(p, "binary")),
                       ("a.ply", ply_bytes(p, "ascii"))]:
        spec = one_scan(tmp_path, name, data)
        raises(lambda: load_frame(spec, 0), "NaN or infinite", name)


def test_bad_pcd_headers(tmp_path):
    good = pcd_bytes(cloud(3), "ascii").decode()
    cases = [
        (good.replace("POINTS 3", "POINTS 1000000000000").replace("WIDTH 3", "WIDTH 1000000000000"), "limit"),
        (good.replace("FIELDS x y z", "FIELDS a b c"), "lack x, y, z"),
        (good.replace("SIZE 4 4 4 1 8", "SIZE 4 4 4"), "differ in length"),
        (good.replace("DATA ascii", "DATA zip"), "unknown DATA mode"),
        (good.replace("DATA ascii\n", ""), "file ends inside the header"),
        (good.replace("TYPE F F F U F", "TYPE F F F U Q"), "unsupported field TYPE"),
        (good[: good.index("DATA ascii") + 11] + "1 2 3 7 0.5\n", "expected 6 numbers"),
        (good.replace("POINTS 3", "POINTS 4"), "4 POINTS"),
    ]
    for text, needle in cases:
        spec = one_scan(tmp_path, "a.pcd", text.encode())
        raises(lambda: load_frame(spec, 0), needle)
    binary = pcd_bytes(cloud(10), "binary")
    spec = one_scan(tmp_path, "a.pcd", binary[:-5])
    raises(lambda: load_frame(spec, 0), "truncated")


def test_bad_ply(tmp_path):
    good = ply_bytes(cloud(3), "binary_little_endian")
    cases = [
        (b"plx\n" + good[4:], "not a PLY"),
        (good.replace(b"element vertex 3", b"element vertex 99999999999"), "limit"),
        (good.replace(b"property double z", b"property double w"), "lacks x, y, z"),
        (good.replace(b"binary_little_endian", b"binary_middle_endian"), "unknown PLY format"),
        (good[:-30], "truncated"),
    ]
    for data, needle in cases:
        spec = one_scan(tmp_path, "a.ply", data)
        raises(lambda: load_frame(spec, 0), needle, "a.ply")


def test_bad_images(tmp_path):
    png, _ = png_bytes(16, 32)
    for data, needle in [(b"not an image at all", "corrupt"), (png[: len(png) // 2], "corrupt"),
                         (b"", "corrupt"), (png_bytes(32, 16)[0], "wider than tall")]:
        spec = one_image(tmp_path, "a.png", data)
        raises(lambda: load_frame(spec, 0), needle, "a.png")
    huge = bytearray(png)
    huge[16:24] = struct.pack(">II", 40000, 20000)  # IHDR claims 800 Mpixel
    spec = one_image(tmp_path, "a.png", bytes(huge))
    raises(lambda: load_frame(spec, 0), "over the limit")


@pytest.mark.parametrize("poses, needle", [
    ([pose_line(0)], "1 poses for 2 frames"),
    ([pose_line(0), "1 0 0 0 0 1 0 0 0 0 1"], "expected 12 numbers"),
    ([pose_line(0), pose_line(1).replace("1", "x", 1)], "not a number"),
    ([pose_line(0), "1 0 0 0 0 1 0 0 0 0 1 nan"], "NaN"),
    ([pose_line(0), "2 0 0 0 0 1 0 0 0 0 1 0"], "not a rotation"),
])
def test_bad_poses(tmp_path, poses, needle):
    for k in range(2):
        write_bin(tmp_path / "scans" / f"{k}.bin", cloud(3))
    (tmp_path / "poses.txt").write_text("\n".join(poses) + "\n")
    err = raises(lambda: open_dataset(tmp_path), needle)
    assert "poses.txt" in err.where


@pytest.mark.parametrize("text, needle", [("0.0\n", "1 timestamps for 2 frames"), ("0.0\nabc\n", "timestamps.txt:2"),
                                          ("0.0 1.0\n2.0\n", "expected 1 numbers")])
def test_bad_timestamps(tmp_path, text, needle):
    for k in range(2):
        write_bin(tmp_path / "scans" / f"{k}.bin", cloud(3))
    (tmp_path / "timestamps.txt").write_text(text)
    raises(lambda: open_dataset(tmp_path), needle)


def test_input_manifest_tracks_changes(tmp_path):
    for k in range(2):
        write_bin(tmp_path / "scans" / f"{k}.bin", cloud(3))
    (tmp_path / "timestamps.txt").write_text("0\n1\n")
    spec = open_dataset(tmp_path)
    before = input_manifest(spec)
    assert [m[0] for m in before] == ["scans/0.bin", "scans/1.bin", "timestamps.txt"]
    assert before[0][1] == 3 * 16
    write_bin(tmp_path / "scans" / "1.bin", cloud(4))
    os.utime(tmp_path / "scans" / "1.bin", ns=(before[1][2] + 10**9, before[1][2] + 10**9))
    after = input_manifest(spec)
    assert after[0] == before[0] and after[1] != before[1] and after[1][1] == 4 * 16


# ---------------------------------------------------------------------------------------- KITTI

def test_kitti_real_scans_and_lidar_poses(tmp_path):
    if not KITTI.is_dir():
        pytest.skip(f"real data not present at {KITTI}")
    velo = tmp_path / "sequences" / "00" / "velodyne"
    velo.mkdir(parents=True)
    for k in range(6):
        (velo / f"{k:06d}.bin").symlink_to(KITTI / f"{k:06d}.bin")
    (tmp_path / "sequences" / "00" / "calib.txt").symlink_to(KITTI / "calib.txt")
    spec = open_dataset(tmp_path)
    assert spec.layout == "kitti" and spec.poses is None and len(spec.frames) == 6
    (tmp_path / "poses").mkdir()
    (tmp_path / "poses" / "00.txt").symlink_to(KITTI / "poses_00_first6.txt")
    spec = open_dataset(tmp_path)

    tr = np.eye(4)
    line = next(ln for ln in (KITTI / "calib.txt").read_text().splitlines() if ln.startswith("Tr:"))
    tr[:3] = np.array(line.split()[1:], float).reshape(3, 4)
    cam = np.loadtxt(KITTI / "poses_00_first6.txt").reshape(-1, 3, 4)
    for k in range(6):
        p = np.eye(4)
        p[:3] = cam[k]
        np.testing.assert_allclose(spec.poses[k], np.linalg.inv(tr) @ p @ tr, atol=1e-12)
    steps = np.linalg.norm(np.diff(spec.poses[:, :3, 3], axis=0), axis=1)
    assert np.all((steps > 0.7) & (steps < 1.0))
    assert 3.8 < spec.poses[5, 0, 3] < 4.6  # LiDAR x = forward: the car drives ahead
    frame = load_frame(spec, 0)
    assert frame.shape == ((KITTI / "000000.bin").stat().st_size // 16, 3) and frame.dtype == np.float32
    assert 50 < np.linalg.norm(frame, axis=1).max() < 130
    names = [m[0] for m in input_manifest(spec)]
    assert "poses/00.txt" in names and "sequences/00/calib.txt" in names and len(names) == 8


def test_kitti_several_sequences_and_errors(tmp_path):
    calib = "P0: " + " ".join(["0"] * 12) + "\nTr: " + pose_line(0.5) + "\n"
    for seq, n in (("00", 2), ("01", 3)):
        for k in range(n):
            write_bin(tmp_path / "sequences" / seq / "velodyne" / f"{k:06d}.bin", cloud(4))
        (tmp_path / "sequences" / seq / "calib.txt").write_text(calib)
        (tmp_path / "sequences" / seq / "times.txt").write_text("\n".join(str(0.1 * k) for k in range(n)))
    (tmp_path / "poses").mkdir()
    (tmp_path / "poses" / "00.txt").write_text("\n".join(pose_line(0, 0, 0) for _ in range(2)))
    (tmp_path / "poses" / "01.txt").write_text("\n".join(pose_line(0, 0, 0) for _ in range(3)))
    spec = open_dataset(tmp_path)
    assert [f.run for f in spec.frames] == [0, 0, 1, 1, 1] and spec.poses.shape == (5, 4, 4)
    np.testing.assert_allclose(spec.poses, np.broadcast_to(np.eye(4), (5, 4, 4)), atol=1e-12)
    np.testing.assert_allclose(spec.timestamps, [0, 0.1, 0, 0.1, 0.2])
    (tmp_path / "poses" / "01.txt").write_text(pose_line(0))
    raises(lambda: open_dataset(tmp_path), "1 poses for 3 frames", "01.txt")
    (tmp_path / "poses" / "01.txt").write_text("\n".join(pose_line(0, 0, 0) for _ in range(3)))
    (tmp_path / "sequences" / "01" / "calib.txt").write_text("P0: 1 2 3\n")
    raises(lambda: open_dataset(tmp_path), "no 'Tr:' line")
    (tmp_path / "sequences" / "01" / "calib.txt").unlink()
    raises(lambda: open_dataset(tmp_path), "calib.txt")


# ---------------------------------------------------------------------------------------- CARMEN

def flaser(ranges, x=0.0, y=0.0, theta=0.0, t=1.0) -> str:
    vals = " ".join(f"{r:g}" for r in ranges)
    return f"FLASER {len(ranges)} {vals} {x} {y} {theta} 9 9 9 {t} host {t}"


def test_carmen_synthetic_geometry_and_filters(tmp_path):
    ranges = [2.0, 0.0, 3.0, 80.0, 5.0]  # -90, -45, 0, 45, 90 degrees; 0 and the max are "no return"
    text = "\n".join(["# comment", "PARAM robot_x 1 nohost 0", "ODOM 0 0 0 0 0 0 0 h 0",
                      flaser(ranges, 1.0, 2.0, math.pi / 2, 5.0), "", flaser([1.0] * 5, t=6.0)]) + "\n"
    log = tmp_path / "robot.log.gz"
    log.write_bytes(gzip.compress(text.encode()))
    spec = open_dataset(log)
    assert spec.layout == "carmen" and spec.name == "robot" and len(spec.frames) == 2
    assert spec.frames[1].source == "robot.log.gz#1" and spec.root == tmp_path
    pts = load_frame(spec, 0)
    np.testing.assert_allclose(pts, [[0, -2, 0], [3, 0, 0], [0, 5, 0]], atol=1e-6)
    np.testing.assert_allclose(spec.poses[0], [[0, -1, 0, 1], [1, 0, 0, 2], [0, 0, 1, 0], [0, 0, 0, 1]], atol=1e-12)
    np.testing.assert_allclose(spec.timestamps, [5.0, 6.0])
    assert input_manifest(spec)[0][0] == "robot.log.gz"


def test_carmen_folder_of_logs_is_several_runs(tmp_path):
    (tmp_path / "b.log").write_text(flaser([1, 2, 3]) + "\n")
    (tmp_path / "a.log").write_text(flaser([1, 2, 3]) + "\n" + flaser([1, 2, 3]) + "\n")
    spec = open_dataset(tmp_path)
    assert [(f.source, f.run) for f in spec.frames] == [("a.log#0", 0), ("a.log#1", 0), ("b.log#0", 1)]


@pytest.mark.parametrize("line, needle", [
    ("FLASER", "reading count"), ("FLASER x 1 2", "reading count"), ("FLASER 3 1 2 3 0 0", "fields for 3"),
    (flaser([1, 2, 3]).replace(" 2 ", " two ", 1), "not a number"), (flaser([1, float("nan"), 3]), "NaN"),
    ("FLASER 0 0 0 0 0 0 0 1 h 1", "out of range"),
])
def test_carmen_malformed_lines_name_file_and_line(tmp_path, line, needle):
    (tmp_path / "x.log").write_text("# header\n" + flaser([1, 2, 3]) + "\n" + line + "\n")
    err = raises(lambda: open_dataset(tmp_path), needle)
    assert err.where.endswith("x.log:3")


def test_carmen_bad_files(tmp_path):
    (tmp_path / "x.log").write_text("# nothing\nODOM 0 0 0 0 0 0 0 h 0\n")
    raises(lambda: open_dataset(tmp_path), "no FLASER")
    (tmp_path / "x.log").unlink()
    (tmp_path / "y.log.gz").write_bytes(b"\x1f\x8b not really gzip")
    raises(lambda: open_dataset(tmp_path), "decompress", "y.log.gz")
    raises(lambda: open_dataset(tmp_path / "plain.txt"), "does not exist")
    (tmp_path / "plain.txt").write_text("x")
    raises(lambda: open_dataset(tmp_path / "plain.txt"), "must be a folder")


def test_carmen_real_fhw():
    log = CARMEN / "fhw-corrected.log.gz"
    if not log.is_file():
        pytest.skip(f"real data not present at {log}")
    spec = open_dataset(log)
    assert len(spec.frames) == 488 and spec.poses.shape == (488, 4, 4)
    assert np.all(np.diff(spec.timestamps) > 0)
    first = gzip.decompress(log.read_bytes()).decode().split("\nFLASER ", 1)[1].split()
    n = int(first[0])
    np.testing.assert_allclose(spec.poses[0, :2, 3], [float(first[n + 1]), float(first[n + 2])])
    counts = [len(load_frame(spec, k)) for k in range(len(spec.frames))]
    assert min(counts) > 50 and max(counts) <= 180
    allpts = np.concatenate(spec.inline_points)
    r = np.linalg.norm(allpts, axis=1)
    assert allpts.dtype == np.float32 and np.all(allpts[:, 2] == 0) and r.max() < 50 and r.min() > 0
    travelled = np.linalg.norm(np.diff(spec.poses[:, :2, 3], axis=0), axis=1).sum()
    assert travelled > 50  # a real trajectory, not a parse of the odometry zeros


# ---------------------------------------------------------------------------------------- fuzzing

@st.composite
def mutated(draw, seed: bytes):
    """Byte-level damage (overwrite, cut, insert, duplicate) and token swaps on a valid file."""
    data = bytearray(seed)
    for _ in range(draw(st.integers(1, 5))):
        op = draw(st.sampled_from(["set", "cut", "insert", "dup", "token"]))
        pos = draw(st.integers(0, max(len(data) - 1, 0)))
        if op == "set" and data:
            data[pos] = draw(st.integers(0, 255))
        elif op == "cut":
            data = data[:pos]
        elif op == "insert":
            data[pos:pos] = draw(st.binary(max_size=12))
        elif op == "dup":
            data[pos:pos] = data[pos: pos + draw(st.integers(1, 64))]
        else:
            tokens = bytes(data).split(b" ")
            k = draw(st.integers(0, len(tokens) - 1))
            tokens[k] = draw(st.sampled_from([b"nan", b"-1", b"1e30", b"abc", b"", b"99999999999999", b"0", b"\n"]))
            data = bytearray(b" ".join(tokens))
    return bytes(data)


def fuzz_frame(tmp: Path, name: str, data: bytes, image: bool = False) -> None:
    try:
        spec = (one_image if image else one_scan)(tmp, name, data)
        assert_valid_frame(spec, load_frame(spec, 0))
    except DatasetError:
        pass


@FUZZ
@given(data=st.one_of(st.binary(max_size=100), mutated(np.ones((6, 4), np.float32).tobytes())))
def test_fuzz_bin(tmp_path, data):
    fuzz_frame(tmp_path, "a.bin", data)


def _npy_seed() -> bytes:
    import io

    buf = io.BytesIO()
    np.save(buf, cloud(4))
    return buf.getvalue()


@FUZZ
@given(data=st.one_of(st.binary(max_size=200), mutated(_npy_seed())))
def test_fuzz_npy(tmp_path, data):
    fuzz_frame(tmp_path, "a.npy", data)


@FUZZ
@given(data=st.one_of(mutated(pcd_bytes(cloud(4), "ascii")), mutated(pcd_bytes(cloud(4), "binary"))))
def test_fuzz_pcd(tmp_path, data):
    fuzz_frame(tmp_path, "a.pcd", data)


@FUZZ
@given(data=st.one_of(mutated(ply_bytes(cloud(4), "ascii")), mutated(ply_bytes(cloud(4), "binary_big_endian"))))
def test_fuzz_ply(tmp_path, data):
    fuzz_frame(tmp_path, "a.ply", data)


@FUZZ
@given(data=st.one_of(st.binary(max_size=64), mutated(png_bytes(8, 16)[0])))
def test_fuzz_image(tmp_path, data):
    fuzz_frame(tmp_path, "a.png", data, image=True)


CARMEN_SEED = "\n".join(["# log", flaser([1, 2, 3, 4]), "ODOM 0 0 0 0 0 0 1 h 1", flaser([2, 2, 2, 2]), ""])


@FUZZ
@given(data=mutated(CARMEN_SEED.encode()))
def test_fuzz_carmen(tmp_path, data):
    (tmp_path / "x.log").write_bytes(data)
    try:
        spec = open_dataset(tmp_path / "x.log")
        assert len(spec.frames) == len(spec.poses) == len(spec.timestamps) >= 1
        for k in range(len(spec.frames)):
            assert_valid_frame(spec, load_frame(spec, k))
    except DatasetError:
        pass


@FUZZ
@given(poses=mutated(("\n".join(pose_line(x, 1, 0.3) for x in range(2)) + "\n").encode()),
       stamps=mutated(b"0.0\n0.1\n"),
       toml=mutated(b'[dataset]\nname = "d"\nmodality = "lidar"\n[sensor]\nh = 1\n'))
def test_fuzz_side_files(tmp_path, poses, stamps, toml):
    if not (tmp_path / "scans").exists():
        for k in range(2):
            write_bin(tmp_path / "scans" / f"{k}.bin", cloud(3))
    (tmp_path / "poses.txt").write_bytes(poses)
    (tmp_path / "timestamps.txt").write_bytes(stamps)
    (tmp_path / "dataset.toml").write_bytes(toml)
    try:
        spec = open_dataset(tmp_path)
        assert spec.poses is None or spec.poses.shape == (2, 4, 4)
        assert spec.timestamps is None or spec.timestamps.shape == (2,)
    except DatasetError:
        pass


def test_max_points_cap_is_sane():
    assert 1_000_000 <= MAX_POINTS <= 100_000_000
