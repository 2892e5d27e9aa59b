"""Readers that turn driving logs into typed frames (``records``): Waymo v2 Parquet, synthetic data."""
