"""``rp2build preview``'s typed config (no torch: the previews read shards through ``rp2build.io``)."""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass(frozen=True)
class PreviewConfig:
    """``rp2build preview``: PNG panels of samples and ``OUT/dataset.md``, the dataset card."""

    out: str = field(metadata={"help": "output folder of a built dataset"})
    sample: tuple[str, ...] = field(
        default=(), metadata={"help": "sample ids to draw (default: --count samples of each split, evenly spaced)"}
    )
    count: int = field(default=3, metadata={"help": "samples per split manifest drawn when no --sample is given"})
    splits: tuple[str, ...] = field(
        default=("train", "val"), metadata={"help": "manifests the card counts and the previews draw from"}
    )
    densify_radius_px: float = field(
        default=6.0,
        metadata={"help": "the reconstruction spreads each ground-truth gamma this far (pixels); farther keep 0"},
    )
    card: bool = field(default=True, metadata={"help": "also write OUT/dataset.md and its histograms"})
