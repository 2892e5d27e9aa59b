"""MCAP drive recordings (ROS 2 bags, Foxglove recordings) as a source of typed frames (``reader``).

Public API: :class:`McapDataset`, :class:`McapSegment` (the Waymo reader's interface; conventions in
:mod:`rp2build.sources.mcap.reader`), message decoding of both families in :mod:`.messages`, the transform tree
in :mod:`.tf`, ROS 2 message definitions for writers in :mod:`.ros2_msgs`.

The segment's parts: record reading and footer recovery in :mod:`.recording`, calibrations (over time) in
:mod:`.calibration`, frame streaming and decoding in :mod:`.frames`, the ground height in :mod:`.ground`.

Note: inside this package ``import mcap`` still means the ``mcap`` library (absolute imports).
"""

from rp2build.sources.mcap.reader import McapDataset, McapSegment

__all__ = ["McapDataset", "McapSegment"]
