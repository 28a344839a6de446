"""Evaluation: retrieval and graph metrics against ground truth, and the HTML report."""
