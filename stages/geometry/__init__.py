"""Geometry: SE(3) helpers and the pair checks of verification (ICP for point clouds, ORB + RANSAC on
bearings for panoramas, Scan Context), plus the sharded pair-check plumbing calibrate and verify share."""
