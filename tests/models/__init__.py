"""Tests of conquer.models."""
