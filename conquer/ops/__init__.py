"""Geometric operators (boxes, points) shared by data, models and evaluation."""
