"""Data pipeline: voxelization, the parquet cache, the GT database, prepare."""
