"""What a dataset reader returns: the frames in time order and the side data found beside them."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

SCAN_SUFFIXES = (".bin", ".npy", ".pcd", ".ply")
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
MODALITIES = ("lidar", "panorama")
TOML_NAME = "dataset.toml"


@dataclass(frozen=True)
class FrameRecord:
    source: str  # path relative to the dataset root, "<log>#<k>" for CARMEN scan k, "<log>#<topic>#<k>" for a bag
    run: int  # run / sequence id, 0.. in time order (windows must not cross runs)


@dataclass
class DatasetSpec:
    root: Path  # for a CARMEN log given as a file or a ROS bag: the folder holding it
    name: str
    modality: str  # "lidar" | "panorama"
    layout: str  # "generic" | "kitti" | "carmen" | "rosbag"
    frames: list[FrameRecord]
    poses: np.ndarray | None  # (N,4,4) float64 sensor-to-world
    timestamps: np.ndarray | None  # (N,) float64
    inline_points: list[np.ndarray] | None  # CARMEN: (M,3) float32 per scan, parsed once
    # Side files (poses, timestamps, calib, dataset.toml), relative to root: part of the input manifest.
    side_files: list[str] = field(default_factory=list)
    sensor: dict = field(default_factory=dict)  # the free-form [sensor] table of dataset.toml
    # (N,4,4) float64 the dataset's own odometry (ROS bags, CARMEN FLASER odom, generic odometry.txt), not ground truth
    odometry: np.ndarray | None = None
