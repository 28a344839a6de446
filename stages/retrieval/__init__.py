"""Retrieval: faiss neighbour search and thresholds in descriptor space, and the training-free baselines."""
