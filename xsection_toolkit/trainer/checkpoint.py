"""Checkpoint files: model + optimiser + position in the run + RNG states + config, written atomically.

A checkpoint holds only tensors and plain values (dicts, lists, tuples, str, int, float, bool, None), so it is read
with ``torch.load(weights_only=True)``: a file handed to ``xsection eval``/``predict`` or ``train --init-from`` /
``--resume`` can never run code. Files written before the NumPy RNG state was stored as a tensor hold one NumPy array
and still load (only NumPy's array reconstruction is admitted for them, which runs no code either).
"""

from __future__ import annotations

import os
import pickle
import random
from pathlib import Path

import numpy as np
import torch

from xsection_toolkit.dataset_spec.files import atomic_write, fsync_file
from xsection_toolkit.trainer.model import XSectionNet

FORMAT = "xsection-trainer/1"


def rng_state() -> dict:
    """Every RNG a training step can touch (torch CPU and CUDA, numpy, ``random``), as tensors and plain values."""
    np_state = np.random.get_state(legacy=False)
    # The MT19937 key as an int64 tensor: a NumPy array would need more than the restricted unpickler admits.
    np_state["state"] = {"key": torch.from_numpy(np_state["state"]["key"].astype(np.int64)),
                         "pos": int(np_state["state"]["pos"])}
    return {"torch": torch.get_rng_state(), "numpy": np_state, "random": random.getstate(),
            "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None}


def set_rng_state(state: dict) -> None:
    """Restore the torch, NumPy and Python random states saved with a checkpoint."""
    torch.set_rng_state(state["torch"])
    np_state = state["numpy"]
    if isinstance(np_state, dict):
        np_state = {**np_state, "state": {"key": np.asarray(np_state["state"]["key"], dtype=np.int64).astype(np.uint32),
                                          "pos": int(np_state["state"]["pos"])}}
    np.random.set_state(np_state)  # older checkpoints: the legacy (name, key array, pos, has_gauss, gauss) tuple
    random.setstate(state["random"])
    if state.get("cuda") is not None and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


# What the restricted unpickler admits besides tensors: anything else in a payload would make the file unloadable.
_PLAIN = (str, int, float, bool, type(None), torch.Size, torch.dtype, torch.device)


def _check_plain(value, where: str) -> None:
    if isinstance(value, torch.Tensor) or type(value) in _PLAIN:  # type(): NumPy scalars subclass float
        return
    if isinstance(value, dict):
        for k, v in value.items():
            if type(k) not in _PLAIN:
                raise TypeError(f"checkpoint field {where}: key {k!r} is a {type(k).__name__}")
            _check_plain(v, f"{where}.{k}")
    elif isinstance(value, (list, tuple)) and type(value) in (list, tuple):
        for i, v in enumerate(value):
            _check_plain(v, f"{where}[{i}]")
    else:
        raise TypeError(f"checkpoint field {where} is a {type(value).__name__}; checkpoints hold only tensors and "
                        f"plain values (store it as a tensor, a dict of primitives or a JSON string)")


def save(path: str | os.PathLike, payload: dict) -> None:
    """``torch.save`` to a temporary name, then rename: a crash never leaves half a checkpoint.

    Raises
    ------
    TypeError
        ``payload`` holds something other than tensors and plain values, which :func:`load` would refuse: it is
        caught here, before a run writes checkpoints nothing can read.
    """
    _check_plain(payload, "payload")
    with atomic_write(path) as tmp:
        torch.save({"format": FORMAT, **payload}, tmp)


def link_or_copy(src: str | os.PathLike, dst: str | os.PathLike) -> None:
    """Make ``dst`` the same file as ``src``: a hard link (no second 100+ MB write; ``src`` is later replaced by
    rename, which leaves the link's inode alone), or a copy where links are not supported."""
    import shutil

    src, dst = Path(src), Path(dst)
    # A link's data are already on disk (they are src's): only a copy needs the fsync.
    with atomic_write(dst, fsync=False) as tmp:
        try:
            os.link(src, tmp)
        except OSError:
            shutil.copyfile(src, tmp)
            fsync_file(tmp)


def _legacy_numpy_globals() -> dict:
    """What a checkpoint with a NumPy RNG array (before it was stored as a tensor) references, by pickled name."""
    try:
        from numpy._core.multiarray import _reconstruct
    except ImportError:  # NumPy < 1.26 has no numpy._core
        from numpy.core.multiarray import _reconstruct
    uint32_dtype = type(np.dtype(np.uint32))
    return {"numpy.core.multiarray._reconstruct": _reconstruct, "numpy._core.multiarray._reconstruct": _reconstruct,
            "numpy.ndarray": np.ndarray, "numpy.dtype": np.dtype,
            f"{uint32_dtype.__module__}.{uint32_dtype.__name__}": uint32_dtype}


def _read(path: Path, map_location):
    """``torch.load`` with the restricted unpickler; every way the file can fail is a ValueError naming it."""
    unreadable = f"{path}: not a readable X-Section trainer checkpoint (truncated, or not a file torch.save wrote)"
    try:
        return torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError:
        pass  # a class or function reference: an older checkpoint's NumPy array, or a file that is none of ours
    except Exception:
        # torch's own message (zip internals, advice to load with weights_only=False) would only mislead here.
        raise ValueError(unreadable) from None
    try:
        unsafe = set(torch.serialization.get_unsafe_globals_in_checkpoint(path))
    except Exception:
        raise ValueError(unreadable) from None
    legacy = _legacy_numpy_globals()
    if not unsafe or not unsafe <= set(legacy):
        raise ValueError(f"{path}: refused, not an X-Section trainer checkpoint: it references Python objects "
                         f"({', '.join(sorted(unsafe)) or 'unknown'}) beyond the tensors and plain values a "
                         f"checkpoint holds, and loading them could run code")
    try:
        with torch.serialization.safe_globals([(obj, name) for name, obj in legacy.items()]):
            return torch.load(path, map_location=map_location, weights_only=True)
    except Exception:
        raise ValueError(unreadable) from None


def load(path: str | os.PathLike, map_location="cpu") -> dict:
    """Load a trainer checkpoint with the restricted unpickler (tensors and plain values only).

    Parameters
    ----------
    path
        The checkpoint (``last.pt`` / ``best.pt`` of a run).
    map_location
        As for ``torch.load``.

    Returns
    -------
    dict
        The payload :func:`save` was given, plus ``"format"``.

    Raises
    ------
    FileNotFoundError
        No file at ``path``.
    ValueError
        The file, named in the message, is truncated, is not a toolkit checkpoint, or references Python objects
        (a pickle payload); nothing in it is run.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: checkpoint not found")
    ckpt = _read(path, map_location)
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
