"""Profiles: ``ci`` (seconds per notebook), ``course`` (default: minutes on a 2-core laptop
CPU) and ``paper`` (the official configuration, for a GPU), chosen by ``CAPE_LITE_PROFILE``.

Notebooks and commands read every size from here, never from a second hard-coded copy.
Later chapters add their own fields (dataset sizes, epochs, …) to :class:`Profile`.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import torch

__all__ = ["Profile", "PROFILES", "get_profile", "device", "cache_dir"]


@dataclass(frozen=True)
class Profile:
    name: str
    body: str              # the body the chapters use by default
    render_size: tuple     # pyvista window (width, height) for static figures
    n_check_samples: int   # random shapes/poses for the from-scratch vs library checks
    bench_repeats: int     # timing repeats in benchmarks
    synth_sequences: int = 2    # SynthCAPE sequences per outfit type
    synth_frames: int = 8       # frames per sequence
    synth_batch: int = 8        # sequences draped at once
    model_body: str = "openbody-2k"  # the body SynthCAPE is stored on and the network is built on


PROFILES = {
    "ci": Profile("ci", body="openbody-2k", render_size=(480, 360), n_check_samples=4, bench_repeats=3,
                  synth_sequences=2, synth_frames=6, synth_batch=8),
    # many short sequences rather than few long ones: each sequence is one garment, and the
    # networks learn garments (notebook 05: 128 × 10 beats 32 × 40 frames at the same cost)
    "course": Profile("course", body="openbody-7k", render_size=(900, 600), n_check_samples=16, bench_repeats=10,
                      synth_sequences=128, synth_frames=10, synth_batch=32),
    "paper": Profile("paper", body="openbody-7k", render_size=(1200, 800), n_check_samples=64, bench_repeats=20,
                     synth_sequences=150, synth_frames=50, synth_batch=32, model_body="openbody-7k"),
}


def get_profile(name: str | None = None) -> Profile:
    """The profile named by ``name`` or ``$CAPE_LITE_PROFILE`` (default ``course``)."""
    name = name or os.environ.get("CAPE_LITE_PROFILE", "course")
    if name not in PROFILES:
        raise ValueError(f"unknown profile {name!r}: expected one of {sorted(PROFILES)} (set CAPE_LITE_PROFILE)")
    return PROFILES[name]


def device() -> torch.device:
    """CUDA when available, else CPU (everything in the course runs on CPU)."""
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


def cache_dir() -> Path:
    """``$CAPE_LITE_CACHE`` or ``~/.cache/cape_lite`` (never inside ``data_samples/``)."""
    p = Path(os.environ.get("CAPE_LITE_CACHE", Path.home() / ".cache" / "cape_lite"))
    p.mkdir(parents=True, exist_ok=True)
    return p
