"""Synthetic dataset configuration: defaults, loading (YAML or JSON) and validation against the schema."""

from __future__ import annotations

import copy
import json
from pathlib import Path
from typing import Any

import numpy as np

from xsection_toolkit.dataset_spec.camera import (
    NYU_K,
    YCBV_K_0000_0059,
    CameraError,
    check_intrinsics,
    scale_intrinsics,
)
from xsection_toolkit.dataset_spec.crop import CROP_SIZE
from xsection_toolkit.dataset_spec.schema import first_error, first_non_finite

SCHEMA_PATH = Path(__file__).with_name("config.schema.json")

DEFAULTS: dict[str, Any] = {
    "name": "xsection-synthetic",
    "seed": 0,
    "objects": {"type": "embedded"},
    "views_per_object": 2000,  # the paper: 2000 views per object
    "image": {"width": 640, "height": 480, "intrinsics": "nyu"},
    "camera": {"distance_m": [0.35, 1.1], "elevation_deg": [-20.0, 80.0], "roll_deg": [-20.0, 20.0],
               "center_jitter": 0.35},
    "object_pose": {"random_rotation": True, "scale": [1.0, 1.0]},
    # The paper's domain randomisation: random number of lights, intensity, colour and position.
    "lights": {"count": [1, 4], "intensity_w": [10.0, 150.0], "distance_m": [0.6, 2.5], "saturation": [0.0, 0.6],
               "types": ["point", "area", "spot"], "world_strength": [0.05, 0.6]},
    "material": {"hue_shift": [-0.5, 0.5], "value_scale": [0.5, 1.5], "roughness": [0.2, 1.0], "metallic": [0.0, 0.3]},
    "background": {"type": "procedural", "count": 64, "holes": True},  # + "resize": False (a smaller frame is an error)
    "compose": {"min_gap_m": 0.05, "depth_noise_m": 0.0, "hole_fraction": 0.0},
    "crop": {"width": CROP_SIZE[0], "height": CROP_SIZE[1], "margin": 1.0},
    # RGB path tracing and denoising: the cheapest settings that keep object-region PSNR against a 512-spp
    # reference (BENCHMARKS.md, render quality); device "auto" takes a GPU when Cycles sees one.
    "render": {"samples": 16, "denoise": True, "region": "crop", "threads": None, "device": "auto",
               "max_bounces": 4, "adaptive_threshold": 0.0, "light_tree": True, "denoise_quality": "high",
               "denoise_prefilter": "none", "denoise_guides": "albedo_normal", "sampling_pattern": "blue_noise",
               "rgb_grid": "crop", "layers": 1},
    "samples_per_shard": 64,
    "validation_fraction": 0.1,
    # Whole objects held out (split "test_objects"): names, or a fraction drawn from the seed; none by default.
    "holdout_objects": [],
    "min_visible_px": 64,
    # Distractor objects around and in front of the target (off by default: BENCHMARKS.md, clutter throughput).
    # ``occlusion`` is the range of the target's occluded fraction (1 - visible / amodal pixels) a sample must
    # fall in; ``source`` "same" draws distractors from ``objects``, or is an object-source mapping of its own.
    "clutter": {"enabled": False, "distractors": [1, 3], "occlusion": [0.0, 0.6], "source": "same",
                "support_plane": False, "placement_attempts": 24, "render_attempts": 3},
}


class ConfigError(ValueError):
    """An invalid configuration; the message names the file and the field."""


def merge(base: dict, override: dict) -> dict:
    """``override`` merged into a deep copy of ``base``, mapping by mapping (``objects``, ``background`` and
    ``clutter.source`` are replaced whole)."""
    out = copy.deepcopy(base)
    for k, v in override.items():
        out[k] = merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) and k not in ("objects", "background", "source") else copy.deepcopy(v)
    return out


def validate(data: Any, source: str = "<config>") -> None:
    """Raise :class:`ConfigError` naming ``source`` and the field if ``data`` breaks ``config.schema.json``."""
    problem = first_error(SCHEMA_PATH, data)
    if problem:
        raise ConfigError(f"{source}: {problem}")


def load_config(path: Path | str | None = None, overrides: dict | None = None) -> dict:
    """The full configuration: DEFAULTS, then the file's keys (YAML or JSON), then ``overrides``."""
    data: dict = {}
    source = "<defaults>"
    if path is not None:
        path = Path(path)
        source = str(path)
        try:
            text = path.read_text()
        except OSError as exc:
            raise ConfigError(f"{path}: cannot read config ({exc.strerror})") from exc
        try:
            if path.suffix in (".yaml", ".yml"):
                import yaml

                data = yaml.safe_load(text) or {}
            else:
                data = json.loads(text)
        except Exception as exc:
            raise ConfigError(f"{path}: cannot parse config: {exc}") from exc
        if not isinstance(data, dict):
            raise ConfigError(f"{path}: top level must be a mapping of fields")
        validate(data, source)
        base = path.parent
        for section, key in (("objects", "root"), ("objects", "cache_dir"), ("background", "path"), ("background", "root")):
            if isinstance(data.get(section), dict) and key in data[section]:
                p = Path(data[section][key]).expanduser()
                data[section][key] = str(p if p.is_absolute() else base / p)
        clutter_source = (data.get("clutter") or {}).get("source") if isinstance(data.get("clutter"), dict) else None
        if isinstance(clutter_source, dict):
            for key in ("root", "cache_dir"):
                if key in clutter_source:
                    p = Path(clutter_source[key]).expanduser()
                    clutter_source[key] = str(p if p.is_absolute() else base / p)
    config = merge(DEFAULTS, data)
    if overrides:
        config = merge(config, overrides)
    validate(config, source)
    bad = first_non_finite(config)
    if bad:
        raise ConfigError(f"{source}: field '{bad[0]}': {bad[1]} is not a finite number")
    for section, name in RANGES:
        lo, hi = config[section][name]
        if lo > hi:
            raise ConfigError(f"{source}: field '{section}.{name}': low {lo} exceeds high {hi}")
    intrinsics(config, source)
    return config


#: The ``[low, high]`` fields drawn uniformly per sample; low must not exceed high.
RANGES = (("camera", "distance_m"), ("camera", "elevation_deg"), ("camera", "roll_deg"),
          ("object_pose", "scale"), ("lights", "count"), ("lights", "intensity_w"), ("lights", "distance_m"),
          ("lights", "saturation"), ("lights", "world_strength"), ("material", "hue_shift"),
          ("material", "value_scale"), ("material", "roughness"), ("material", "metallic"),
          ("clutter", "distractors"), ("clutter", "occlusion"))


def intrinsics(config: dict, source: str = "<config>") -> np.ndarray:
    """(3, 3) float64 full-frame K of the configured image size (named cameras scaled from 640x480)."""
    image = config["image"]
    w, h, spec = image["width"], image["height"], image["intrinsics"]
    if isinstance(spec, str):
        K = np.array(NYU_K if spec == "nyu" else YCBV_K_0000_0059)
        if (w, h) != (640, 480):
            if abs(w / 640 - h / 480) > 1e-9:
                raise ConfigError(f"field 'image': a named camera needs a 4:3 image, got {w}x{h}")
            K = scale_intrinsics(K, w / 640)
        return K
    K = np.array(spec, dtype=np.float64)
    try:
        check_intrinsics(K, w, h, where=f"{source}: field 'image.intrinsics'")
    except CameraError as exc:
        raise ConfigError(str(exc)) from exc
    return K
