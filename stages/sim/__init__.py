"""The simulator: a procedural town (world), a drive through it with revisits (drive), ray-cast LiDAR
and panoramas (render), and a dataset folder writer (dataset)."""
