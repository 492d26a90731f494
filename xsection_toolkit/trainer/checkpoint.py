"""Checkpoint files: model + optimiser + position in the run + RNG states + config, written atomically."""

from __future__ import annotations

import os
import random
from pathlib import Path

import numpy as np
import torch

from xsection_toolkit.trainer.model import XSectionNet

FORMAT = "xsection-trainer/1"


def rng_state() -> dict:
    """Every RNG a training step can touch (torch CPU and CUDA, numpy, ``random``)."""
    return {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "random": random.getstate(),
            "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None}


def set_rng_state(state: dict) -> None:
    """Restore the torch, NumPy and Python random states saved with a checkpoint."""
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["random"])
    if state.get("cuda") is not None and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def save(path: str | os.PathLike, payload: dict) -> None:
    """``torch.save`` to a temporary name, then rename: a crash never leaves half a checkpoint."""
    path = Path(path)
    tmp = path.with_name(path.name + f".tmp-{os.getpid()}")
    torch.save({"format": FORMAT, **payload}, tmp)
    os.replace(tmp, path)


def link_or_copy(src: str | os.PathLike, dst: str | os.PathLike) -> None:
    """Make ``dst`` the same file as ``src``: a hard link (no second 100+ MB write; ``src`` is later replaced by
    rename, which leaves the link's inode alone), or a copy where links are not supported."""
    import shutil

    src, dst = Path(src), Path(dst)
    tmp = dst.with_name(dst.name + f".tmp-{os.getpid()}")
    try:
        os.link(src, tmp)
    except OSError:
        shutil.copyfile(src, tmp)
    os.replace(tmp, dst)


def load(path: str | os.PathLike, map_location="cpu") -> dict:
    """Load a trainer checkpoint; the error names the file if it is not one."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: checkpoint not found")
    # Not weights_only: the payload holds numpy RNG states and the config dict, and we only load our own files.
    ckpt = torch.load(path, map_location=map_location, weights_only=False)
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT or "model" not in ckpt:
        raise ValueError(f"{path}: not an X-Section trainer checkpoint (field 'format' != {FORMAT!r})")
    return ckpt


def load_model(path: str | os.PathLike, device: str | torch.device = "cpu") -> tuple[XSectionNet, dict]:
    """Rebuild the network of a checkpoint with its weights, in eval mode; returns (model, checkpoint dict)."""
    from xsection_toolkit.trainer.preprocess import DEPTH_SCALE, SCALE_UNIT_PX

    ckpt = load(path)
    if ckpt.get("depth_scale", DEPTH_SCALE) != DEPTH_SCALE:
        raise ValueError(f"{path}: field 'depth_scale' is {ckpt['depth_scale']}, this preprocessing uses {DEPTH_SCALE}")
    if ckpt.get("scale_unit_px", SCALE_UNIT_PX) != SCALE_UNIT_PX:
        raise ValueError(f"{path}: field 'scale_unit_px' is {ckpt['scale_unit_px']}, this preprocessing uses "
                         f"{SCALE_UNIT_PX}")
    model = XSectionNet(pretrained=None, **ckpt["model_config"])
    model.load_state_dict(ckpt["model"])
    # The silhouette the network was trained on ("visible" mask or "amodal"); predict_frame must feed the same.
    model.mask_input = ckpt["config"].get("mask_input") or "visible"
    return model.to(device).eval(), ckpt
