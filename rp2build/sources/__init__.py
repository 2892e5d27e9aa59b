"""Readers that turn driving logs into typed frames (``records``): Waymo v2 Parquet, MCAP recordings, synthetic data.

:func:`open_dataset` picks the reader of an input (``rp2build.sources.open``).
"""

from rp2build.sources.open import is_mcap_input, open_dataset

__all__ = ["is_mcap_input", "open_dataset"]
