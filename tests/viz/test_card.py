import numpy as np

from rp2build.viz import card


def test_histogram_counts_with_under_and_overflow():
    h = card.Histogram(0.0, 1.0, 4)
    h.add(np.array([-1.0, 0.1, 0.3, 0.3, 0.99, 1.0, np.nan]))
    assert h.counts.tolist() == [1, 2, 0, 1] and h.under == 1 and h.over == 1 and h.total == 6
    img = card.draw_histogram({"train": h, "val": h}, "test", "m")
    assert img.shape == (360, 720, 3) and img.dtype == np.uint8 and (img < 255).any()


def test_card_counts_skips_and_histograms(viz_dataset):
    path = card.write_card(viz_dataset)
    text = path.read_text()
    assert "| train | 4 (1) | 4 (1) | 0 (0) | 0 (0) | 8 (2) |" in text
    assert "| `no_baseline` | 2 |" in text and "| `plane_failed:too_few_inliers` | 1 |" in text
    for name in ("height", "depth", "gamma"):
        assert (viz_dataset / "card" / f"hist_{name}.png").is_file() and f"card/hist_{name}.png" in text
    stats = card.gather_statistics(viz_dataset, ("train", "val"))
    assert stats["summary"]["val"]["samples"] == 3
    assert stats["histograms"]["depth"]["val"].total == stats["summary"]["val"]["points_mean"] * 3
