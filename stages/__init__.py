"""The stages of the pipeline, one module each, in pipeline order:

    ingest     read every frame once; network inputs and verification data per frame
    temporal   initial labels: positives within the temporal window, negatives beyond k*n
    calibrate  per-frame verification thresholds from each frame against its temporal neighbours
    train      one epoch of the descriptor network (learned variants), or
    describe   the training-free baselines' descriptors (scancontext, vlad) in place of the epochs
    expand     faiss neighbours in descriptor space under tau_i: the candidate pairs
    verify     geometric check of each candidate pair
    merge      verified pairs join the positives and leave the negatives
    consistency  a robust pose graph of odometry + verified loop closures; flags the ones that disagree
    export     the topology graph and SLAM-ready files
    evaluate   metrics and figures against ground-truth poses, when there are any
    report     report.html for every run: closures, edges, scores, stage times, problems (+ evaluate's)

Each has `main(conf, inputs, out, env) -> dict`, a `VERSION` and the config `SECTIONS` it reads; the
runner (pipeline/) alone decides what runs. The algorithms they use live in sub-packages by concern:
io/ (dataset readers, frame decoders and preparation, export formats), geometry/ (pair checks),
learning/ (networks, training, labels), retrieval/ (neighbour search, baselines), evaluation/ (metrics,
report) and sim/ (the simulator). Nothing here imports pipeline/.
"""
