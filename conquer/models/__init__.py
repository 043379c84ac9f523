"""Detector modules: sparse 3D backbone, BEV neck, transformer decoder and heads."""
