"""Evaluation front ends: detection and recognition scored against labels of real frames (``real``)."""
