"""Typed configs of the bundled trainer, the evaluation and ``check-shards`` (the previews': ``rp2build.viz``).

One command = one frozen dataclass here + one ``run(config)``; the CLI builds ``--field-name`` options from the
fields (``metadata["help"]``) and fills them from a pipeline file's ``[train]`` / ``[eval]``
table when ``--config`` is given. Every config is flat (no nested tables), so option names never clash.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal


def _f(default: Any, help: str) -> Any:  # noqa: A002 - argparse's word
    if isinstance(default, list | dict):
        raise TypeError("use tuples for sequence defaults")
    return field(default=default, metadata={"help": help})


def _req(help: str) -> Any:  # noqa: A002
    return field(metadata={"help": help})


ModelName = Literal["rpanet", "gammanet", "targetnet"]


@dataclass(frozen=True)
class TrainConfig:
    """``rp2build train``: fit RPANet (or the GammaNet baseline) on a split manifest of a built dataset.

    Convention: the network sees the images resized by ``scale`` (pixel centres: ``u' = (u + 0.5) s - 0.5``),
    with ``K`` scaled to match; gamma is resolution independent. Same config and seed, same weights.
    """

    data: str = _req("output folder of a built dataset (holds dataset.json, splits/, samples/)")
    split: str = _f("train", "manifest to train on (splits/<split>.jsonl)")
    run_dir: str = _f("", "folder for checkpoints and logs (default: <data>/train/<model>)")
    model: ModelName = _f(
        "rpanet", "rpanet: shared encoder + local cross-attention; gammanet: the stacked pair, no attention; "
        "targetnet: the target image alone"
    )
    scale: float = _f(0.25, "image scale seen by the network (0.25: 960x512 -> 240x128)")
    channels: int = _f(32, "feature channels of the encoder at 1/2 resolution (doubled at 1/4 and below)")
    attention_field: int = _f(9, "k of the k x k attention field (odd)")
    attention_dilation: int = _f(1, "dilation of the attention field, feature pixels")
    attention_dim: int = _f(16, "channels of Q and K in the cross-attention")
    relative_embedding: bool = _f(True, "add the learnable relative embedding r to the attended values")
    stop_gradient: bool = _f(True, "stop the gradient on the features of the warped source (the paper's 'DE')")
    steps: int = _f(600, "optimiser steps")
    batch_size: int = _f(4, "samples per step")
    lr: float = _f(1e-3, "Adam learning rate (beta1 0.9, beta2 0.999)")
    lr_drop_at: float = _f(0.7, "divide the learning rate by 10 after this fraction of the steps (1: never)")
    weight_sparse: float = _f(1.0, "lambda_s: sparse L1 on gamma at the ground-truth points")
    sparse_at: Literal["points", "cells"] = _f(
        "points", "points: gamma sampled bilinearly at every ground-truth point; cells: the nearest point per cell"
    )
    weight_photo: float = _f(1.0, "lambda_p: photometric loss between I_t and I_s^w sampled at p_t + u_res")
    exclude_moving: bool = _f(
        True, "photometric loss: leave out target pixels on moving objects (where the shards have masks)"
    )
    weight_smooth: float = _f(0.05, "lambda_sm: second-order edge-aware smoothness of u_res (pixels)")
    ssim_alpha: float = _f(0.85, "alpha of the photometric loss: alpha (1 - SSIM) / 2 + (1 - alpha) L1")
    smooth_beta: float = _f(10.0, "beta of the edge weights exp(-beta |grad I_t|) of the smoothness loss")
    gamma_clip: float = _f(1.0, "the losses clamp gamma to [-clip, clip] before computing the residual flow")
    augment: bool = _f(
        True, "photometric augmentation of the network's input (same jitter on both images; losses on the originals)"
    )
    ema_decay: float = _f(0.99, "the checkpoint's weights are an exponential moving average of this decay (0: off)")
    seed: int = _f(0, "seed of the initial weights, the sample order and the augmentation")
    threads: int = _f(2, "torch CPU threads")
    workers: int = _f(0, "DataLoader worker processes (0: decode in the main process)")
    cache: bool = _f(True, "keep decoded, resized samples in memory after their first use")
    limit: int = _f(0, "use only the first N samples of the manifest (0: all)")
    log_every: int = _f(10, "write the running losses to log.jsonl every N steps")
    checkpoint_every: int = _f(200, "write last.pt every N steps (and at the end)")
    resume: bool = _f(True, "continue from <run_dir>/last.pt when it exists and its config matches")
    progress: bool = _f(True, "show a progress bar with the running losses")


@dataclass(frozen=True)
class EvalConfig:
    """``rp2build eval``: the paper's metrics of one method on one split.

    Convention: metrics are computed at the sparse ground-truth points of the stored (full) resolution; a
    checkpoint's gamma map is sampled bilinearly at those points; depth and height come from gamma with the
    stored plane (``Z = d_t / (gamma + n_t . K^-1 p)``, ``h = gamma Z``).
    """

    data: str = _req("output folder of a built dataset")
    split: str = _f("val", "manifest to evaluate (splits/<split>.jsonl)")
    method: Literal["checkpoint", "zero", "geometry"] = _f(
        "checkpoint", "checkpoint: a trained network (--checkpoint); zero: gamma = 0; geometry: DIS flow -> gamma"
    )
    checkpoint: str = _f("", "checkpoint of 'rp2build train' (last.pt); implies --method checkpoint")
    name: str = _f("", "label of the method in tables and file names (default: the model or method name)")
    out_dir: str = _f("", "folder of the metrics (default: <data>/eval/<split>)")
    height_bins_m: tuple[float, ...] = _f((0.1, 0.3, 0.5, 1.0), "height MAE over points with h below each")
    depth_bins_m: tuple[float, ...] = _f((30.0, 50.0, 80.0), "depth MAE over points with d below each")
    min_depth_m: float = _f(1e-3, "predicted and ground-truth depths are clipped to [min, max]")
    max_depth_m: float = _f(80.0, "only points closer than this count; predictions are capped here")
    dis_preset: Literal["ultrafast", "fast", "medium"] = _f("medium", "geometry: cv2.DISOpticalFlow preset")
    batch_size: int = _f(4, "checkpoint: samples per forward pass")
    threads: int = _f(2, "torch CPU threads")
    limit: int = _f(0, "evaluate only the first N samples of the manifest (0: all)")
    progress: bool = _f(True, "show a progress bar")


@dataclass(frozen=True)
class CheckShardsConfig:
    """``check-shards``: geometry-sensitive checks, then RPANet against every baseline on held-out segments.

    Convention: the networks (``models``) are RPANet with all three losses and the supervised-only baselines
    ``gammanet`` (the stacked pair) and ``targetnet`` (the target image alone); the training-free baselines are
    ``zero``, ``cell_prior`` (median training gamma per ``prior_cell_px`` cell) and ``geometry`` (DIS flow).
    """

    data: str = _req("output folder of a built dataset with train and val manifests")
    out_dir: str = _f("", "folder of the runs and the report (default: <data>/check_shards)")
    models: tuple[str, ...] = _f(("rpanet", "gammanet", "targetnet"), "networks to train and evaluate")
    steps: int = _f(600, "optimiser steps per network")
    batch_size: int = _f(4, "samples per step")
    scale: float = _f(0.25, "image scale seen by the networks")
    channels: int = _f(32, "encoder channels of every network")
    seed: int = _f(0, "seed of the training runs")
    threads: int = _f(2, "torch CPU threads")
    train_split: str = _f("train", "manifest to train on")
    val_split: str = _f("val", "manifest to evaluate on (held-out segments)")
    margins: bool = _f(True, "train the networks and check RPANet against every baseline (height bins, d<30)")
    require_margins: bool = _f(False, "exit 1 also when RPANet does not beat every baseline (default: the exit "
                                      "status is the shards' verdict; the margins are a reported finding)")
    limit_val: int = _f(0, "evaluate only the first N validation samples (0: all)")
    prior_cell_px: int = _f(32, "cell size of the image-free cell prior, stored pixels")
    bootstrap: int = _f(1000, "bootstrap resamples of the validation segments for the confidence intervals")
    confidence: float = _f(0.95, "level of the bootstrap confidence intervals")
    learned_geometry: bool = _f(True, "run the learned geometry test (photometric loss only, clean vs corrupted)")
    geometry_model: str = _f("gammanet", "network of the learned geometry test")
    geometry_steps: int = _f(300, "optimiser steps per run of the learned geometry test")
    geometry_seeds: int = _f(3, "seeds per dataset of the learned geometry test (at least 3 for a spread)")
    geometry_scale: float = _f(0.25, "image scale of the learned geometry test")
    geometry_channels: int = _f(16, "encoder channels of the learned geometry test")
    geometry_corruptions: tuple[str, ...] = _f(
        ("T_x0.5", "T_x2", "cx_+20px", "cx_-20px"), "consistent corruptions the clean copy must beat"
    )
    pna: bool = _f(True, "with margins: train the plane-and-pose network and evaluate RPANet with its H (PNA) and PA")
    pna_steps: int = _f(300, "optimiser steps of the plane-and-pose network")
    pna_channels: int = _f(16, "encoder channels of the plane-and-pose network")
    verify_data: bool = _f(True, "run verify's photometric-optimum data check per segment on every split")
    progress: bool = _f(True, "show progress bars")
