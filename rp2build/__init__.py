"""rp2build: road planar-parallax datasets from driving logs."""

__version__ = "0.1.0"
