"""Evaluation: WOD-exact AP/APH, NMS-based selection, sparsity and false positives."""
