"""Detector modules: sparse 3D backbone, BEV neck, transformer, the decoder and its heads,
PostProcess; the detector itself (ConQueR) in detector.py."""
