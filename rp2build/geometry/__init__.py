"""The geometry core: frames, cameras, the road plane, planar parallax, sparse projection.

Pure numpy; imports nothing above it (no I/O, CLI or config). Frames, signs and formulas follow
``GEOMETRY.md``. Modules: :mod:`.checks` (the shape checker), :mod:`.frames` (rigid transforms, Waymo axes),
:mod:`.camera` (intrinsics, distortion, undistortion maps), :mod:`.plane` (road plane in world and camera frames),
:mod:`.parallax` (homography, residual flow, gamma), :mod:`.projection` (z-buffered sparse projection).
"""
