"""Lateral-offset sensitivity of the LiDAR place descriptors (the opposite lane is 2-4 m away).

Along the outbound leg of the simulated reverse route (bench_quality's `reverse:N`, same seed and town),
every 4th frame is a reference; each query is rendered at a reference place turned by 180 degrees and moved
sideways by d metres (d = 0 ... 4), and retrieval ranks all references. Recall@1 = the top-ranked reference
is the query's own place (within 3 m along the route). Descriptors: Scan Context (ring key + column-shift
re-rank, as the `scancontext` variant) and the trained network of each run (polar, bev or PointNetVLAD
backbone), taken from RUN/model and fed as `embed` feeds a new sequence (stages/learning/embedding.py).

    python bench/bench_lateral.py --run runs/bench/quality-reverse-700-tfvpr \
        --run "tfvpr, bev=runs/x/reverse-700-bev" [--frames 700]
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from bench.common import RESULTS, save  # noqa: E402

OFFSETS = (0.0, 1.0, 2.0, 3.0, 4.0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--run", action="append", required=True,
                        help="run dir with a model/, or LABEL=RUN (the table column; default: the dir's name)")
    parser.add_argument("--frames", type=int, default=700, help="N of the reverse route (its outbound leg)")
    parser.add_argument("--every", type=int, default=4)
    args = parser.parse_args()

    import torch

    from stages.geometry.scancontext import scan_context
    from stages.learning.embedding import network_input
    from stages.learning.nets import backbone_of, load_model
    from stages.retrieval.baselines import ShiftDistance
    from stages.sim.dataset import ROUTE_BLOCK_FRAMES
    from stages.sim.render import render_lidar
    from stages.sim.street import StreetTown
    from stages.sim.track import reverse_route

    route = reverse_route(args.frames, 0)
    town = StreetTown(route.roads, route.half_widths, 0)
    half = args.frames // 2
    refs = np.arange(10, half - 10, args.every)
    worlds: dict[int, object] = {}

    def world(block: int):
        if block not in worlds:
            worlds[block] = town.world(block)
        return worlds[block]

    def render(pose, frame, block):
        return render_lidar(world(block), pose, seed=frame, range_noise_m=0.03)

    ref_clouds = [render(route.poses[i], i, i // ROUTE_BLOCK_FRAMES) for i in refs]
    models = []
    for given in args.run:
        label, _, path = given.rpartition("=")
        run = Path(path)
        model, extra = load_model(run / "model")
        backbone = backbone_of(model)
        models.append((label or f"{run.name} ({backbone})", model.eval(), extra["ingest"], backbone))

    def describe(clouds, params, backbone, model):
        x = np.stack([network_input(c, k, "lidar", params, backbone, model)
                      for k, c in enumerate(clouds)]).astype(np.float32)
        with torch.no_grad():
            return model(torch.from_numpy(x)).numpy()

    ref_sc = np.stack([scan_context(c, 20, 60, 50.0) for c in ref_clouds])
    ref_desc = [describe(ref_clouds, p, b, m) for _, m, p, b in models]
    rows = []
    for d in OFFSETS:
        queries = []
        for k, i in enumerate(refs):
            pose = route.poses[i].copy()
            yaw = np.arctan2(pose[1, 0], pose[0, 0])
            pose[:2, 3] += d * np.array([np.sin(yaw), -np.cos(yaw)])  # to the right of the outbound heading
            turn = np.array([[-1.0, 0, 0], [0, -1.0, 0], [0, 0, 1.0]])
            pose[:3, :3] = pose[:3, :3] @ turn
            queries.append(render(pose, 10_000_000 + i, 1000 + k))  # another visit: other parked cars
        q_sc = np.stack([scan_context(c, 20, 60, 50.0) for c in queries])
        grids = np.concatenate([ref_sc, q_sc])
        dist = ShiftDistance(grids)
        n = len(refs)
        hit_sc = []
        for k in range(n):
            scores = dist(np.full(n, n + k), np.arange(n))
            hit_sc.append(abs(int(np.argmin(scores)) - k) * args.every <= 3)
        row = {"offset_m": d, "scancontext": float(np.mean(hit_sc))}
        for (name, model, params, backbone), refs_d in zip(models, ref_desc):
            q = describe(queries, params, backbone, model)
            nearest = np.argmin(((q[:, None] - refs_d[None]) ** 2).sum(-1), axis=1)
            row[name] = float(np.mean(np.abs(nearest - np.arange(n)) * args.every <= 3))
        rows.append(row)
        print(row, flush=True)
    save("lateral", {"frames": args.frames, "references": int(len(refs)), "rows": rows})
    print(RESULTS / "lateral.json")


if __name__ == "__main__":
    main()
