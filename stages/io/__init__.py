"""Input and output: dataset readers (one module per layout), frame file decoders, per-frame preparation
at ingest, export formats and atomic-write helpers."""
