"""The scene of a segment (city, suburb, highway, night) from features of the whole segment."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

from rp2build.config import SceneRulesConfig

SCENES: tuple[str, ...] = ("city", "suburb", "highway", "night")


@dataclass(frozen=True)
class SegmentFeatures:
    """What the scene rules look at, computed by ``extract`` over every frame of a segment.

    Attributes:
        frames: number of frames of the segment.
        time_of_day, location, weather: the most common value of the segment's ``stats`` (None when absent).
        median_speed_mps: median over frames of the FRONT (or first) camera's speed, m/s.
        pedestrians_per_frame: mean PEDESTRIAN count per frame of ``stats`` (LiDAR counts, else camera counts;
            0 when the stats have none).
    """

    frames: int
    time_of_day: str | None
    location: str | None
    weather: str | None
    median_speed_mps: float
    pedestrians_per_frame: float

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> SegmentFeatures:
        return cls(**d)


def classify_scene(features: SegmentFeatures, rules: SceneRulesConfig) -> tuple[str, str]:
    """The scene of a segment and the rule that decided it (for ``dataset.json``).

    Rules, first that holds: ``night`` when time_of_day is a night value; ``highway`` when the median speed is at
    least the highway threshold; ``city`` when the location is a city location or pedestrians per frame reach the
    city threshold; else ``suburb``.
    """
    if features.time_of_day is not None and features.time_of_day in rules.night_time_of_day:
        return "night", f"time_of_day={features.time_of_day}"
    if features.median_speed_mps >= rules.highway_min_speed_mps:
        return "highway", f"median_speed_mps={features.median_speed_mps:.2f}>={rules.highway_min_speed_mps}"
    if features.location is not None and features.location in rules.city_locations:
        return "city", f"location={features.location}"
    if features.pedestrians_per_frame >= rules.city_min_pedestrians:
        return "city", f"pedestrians_per_frame={features.pedestrians_per_frame:.2f}>={rules.city_min_pedestrians}"
    return "suburb", "no night, highway or city rule held"
