"""The sample plan: every sample's parameters as a pure function of (config, sample index).

No Blender and no file access here, so any shard can be planned, rendered and checked alone, on any
machine. Randomness comes from ``numpy.random.default_rng([seed, stream, index])``: a sample's draws do not
depend on how many samples came before it or which worker renders it.
"""

from __future__ import annotations

import colorsys
from dataclasses import dataclass, field

import numpy as np

from xsection_toolkit.dataset_spec.camera import look_at

STREAM_SAMPLE, STREAM_SPLIT, STREAM_HOLDOUT, STREAM_CLUTTER = 1, 2, 3, 4


@dataclass
class SamplePlan:
    """Everything random about one sample, drawn before rendering (a pure function of config and index).

    Attributes
    ----------
    index, object_id, view : int
        Global sample index, the object it shows and the view number of that object.
    seed : int
        The sample's own seed (depth corruption draws from it).
    split : str
        ``"train"`` or ``"val"``.
    world_from_object : (4, 4) float64
        Object pose, rotation times uniform scale, the object's bounding-box centre at the world origin.
    world_from_camera : (4, 4) float64
        Rigid camera pose, OpenCV axes, metres.
    lights : list of dict
        Scene-JSON light records (see :class:`~xsection_toolkit.dataset_spec.scene.LightSpec`), their intensities
        (W) already exposed for the sample (``lights.exposure``, :func:`expose`).
    material : dict
        Per-object appearance (``hue_shift``, ``value_scale``, ``roughness``, ``metallic``).
    world_strength : float
        Strength of the uniform world light (exposed with the lights).
    background_id : int
        Index into the background source, -1 without backgrounds.
    render_seed : int
        Cycles sampling seed.
    attempt : int
        The view attempt of :func:`plan_sample` that drew it (0 = first view).
    """

    index: int
    object_id: int
    view: int
    seed: int
    split: str
    world_from_object: np.ndarray  # (4, 4) float64; the object's bounding-box centre at the origin
    world_from_camera: np.ndarray  # (4, 4) float64, OpenCV axes
    lights: list = field(default_factory=list)  # scene-JSON light dicts
    material: dict = field(default_factory=dict)
    world_strength: float = 0.3
    background_id: int = -1
    render_seed: int = 0
    attempt: int = 0  # the view attempt that drew this plan (plan_sample's ``attempt``)

    def params(self) -> dict:
        """JSON-ready record stored with the sample."""
        return {"lights": self.lights, "material": self.material, "world_strength": self.world_strength,
                "view": self.view, "render_seed": self.render_seed}


def num_samples(config: dict, num_objects: int) -> int:
    """Samples of the dataset: ``num_objects`` x ``views_per_object``."""
    return num_objects * config["views_per_object"]


def num_shards(config: dict, num_objects: int) -> int:
    """Shards the samples fill, ``samples_per_shard`` each (the last may hold fewer)."""
    n = num_samples(config, num_objects)
    return (n + config["samples_per_shard"] - 1) // config["samples_per_shard"]


def shard_indices(config: dict, num_objects: int, shard: int) -> range:
    """Global sample indices of shard ``shard``."""
    per = config["samples_per_shard"]
    return range(shard * per, min((shard + 1) * per, num_samples(config, num_objects)))


def is_validation(config: dict, object_id: int, view: int) -> bool:
    """Exactly ``round(fraction * views)`` views of each object are validation views (split by view)."""
    from xsection_toolkit.dataset_spec.config import validation_views

    views = config["views_per_object"]
    n_val = validation_views(config)
    order = np.random.default_rng([config["seed"], STREAM_SPLIT, object_id]).permutation(views)
    return bool(np.flatnonzero(order == view)[0] < n_val)


def held_out_objects(config: dict, object_names: list[str]) -> frozenset[int]:
    """Object ids of config ``holdout_objects``: every view of them goes to split ``test_objects``.

    A list names the objects (an unknown name is a :class:`ConfigError` naming the field); a fraction ``f``
    holds out ``max(1, round(f * n))`` of the ``n`` objects (none for ``f == 0``), drawn from the config seed
    alone, so the choice does not depend on view counts or shard layout. At least one object always stays in
    training.
    """
    from xsection_toolkit.dataset_spec.config import ConfigError

    spec = config.get("holdout_objects", [])
    n = len(object_names)
    if isinstance(spec, (int, float)):
        k = 0 if spec == 0 else max(1, int(round(spec * n)))
        ids = frozenset(int(i) for i in np.random.default_rng([config["seed"], STREAM_HOLDOUT]).permutation(n)[:k])
    else:
        unknown = sorted(set(spec) - set(object_names))
        if unknown:
            raise ConfigError(f"field 'holdout_objects': unknown object name(s) {unknown}; "
                              f"the objects are {object_names}")
        ids = frozenset(object_names.index(name) for name in spec)
    if n and len(ids) >= n:
        raise ConfigError(f"field 'holdout_objects': holds out all {n} objects; at least one must stay in training")
    return ids


def _uniform(rng, lo_hi) -> float:
    lo, hi = lo_hi
    return float(rng.uniform(lo, hi)) if hi > lo else float(lo)


def _random_rotation(rng) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def plan_sample(config: dict, index: int, num_objects: int, num_backgrounds: int, K: np.ndarray,
                attempt: int = 0, held_out: frozenset[int] = frozenset()) -> SamplePlan:
    """Parameters of sample ``index``: object, poses, lights, material, background, split and seeds.

    ``attempt`` > 0 draws a fresh view for the same sample (used when a view shows too little of the object).
    ``held_out``: object ids whose views all go to split ``test_objects`` (:func:`held_out_objects`); the
    other draws do not depend on it. With ``lights.exposure: auto`` the drawn lights and world are scaled by
    :func:`expose` to a key drawn in ``lights.key`` (the drawn watts alone put a white surface facing an area
    light of the default range at up to 15x the display's white); the other draws are those of ``none``.
    """
    views = config["views_per_object"]
    object_id, view = divmod(index, views)
    if object_id >= num_objects:
        raise IndexError(f"sample {index} is past the last one ({num_objects * views - 1})")
    rng = np.random.default_rng([config["seed"], STREAM_SAMPLE, index] + ([attempt] if attempt else []))
    seed = int(rng.integers(0, 2**31 - 1))

    pose_cfg, cam_cfg = config["object_pose"], config["camera"]
    world_from_object = np.eye(4)
    if pose_cfg["random_rotation"]:
        world_from_object[:3, :3] = _random_rotation(rng)
    scale = _uniform(rng, pose_cfg["scale"])
    world_from_object[:3, :3] *= scale

    # Camera on a sphere around the object; the look-at point is moved so the object lands off-centre.
    distance = _uniform(rng, cam_cfg["distance_m"])
    azimuth = rng.uniform(0, 2 * np.pi)
    elevation = np.radians(_uniform(rng, cam_cfg["elevation_deg"]))
    eye = distance * np.array([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)])
    world_from_camera = look_at(eye, np.zeros(3))
    roll = np.radians(_uniform(rng, cam_cfg["roll_deg"]))
    c, s = np.cos(roll), np.sin(roll)
    world_from_camera[:3, :3] = world_from_camera[:3, :3] @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    jitter = cam_cfg["center_jitter"] * rng.uniform(-1, 1, size=2)
    # Shift the camera sideways so the object's centre projects at (cx, cy) + jitter * half-frame.
    w, h = config["image"]["width"], config["image"]["height"]
    du, dv = jitter * np.array([w / 2, h / 2])
    offset_cam = np.array([-du / K[0, 0], -dv / K[1, 1], 0.0]) * distance
    world_from_camera[:3, 3] += world_from_camera[:3, :3] @ offset_cam

    light_cfg = config["lights"]
    lights = []
    for _ in range(int(rng.integers(light_cfg["count"][0], light_cfg["count"][1] + 1))):
        d = _uniform(rng, light_cfg["distance_m"])
        direction = rng.normal(size=3)
        direction[2] = abs(direction[2]) + 0.2  # mostly from above, like rooms
        direction /= np.linalg.norm(direction)
        hue, sat = rng.uniform(), _uniform(rng, light_cfg["saturation"])
        lights.append({"type": str(rng.choice(light_cfg["types"])), "position": (d * direction).tolist(),
                       "target": [0.0, 0.0, 0.0], "color": list(colorsys.hsv_to_rgb(hue, sat, 1.0)),
                       "intensity": _uniform(rng, light_cfg["intensity_w"]) * d * d, "radius": 0.1})
    mat_cfg = config["material"]
    material = {"hue_shift": _uniform(rng, mat_cfg["hue_shift"]), "value_scale": _uniform(rng, mat_cfg["value_scale"]),
                "roughness": _uniform(rng, mat_cfg["roughness"]), "metallic": _uniform(rng, mat_cfg["metallic"])}
    background_id = int(rng.integers(0, num_backgrounds)) if num_backgrounds > 0 else -1
    split = ("test_objects" if object_id in held_out else
             "val" if is_validation(config, object_id, view) else "train")
    world_strength = _uniform(rng, light_cfg["world_strength"])
    render_seed = int(rng.integers(0, 2**16))
    if light_cfg["exposure"] == "auto":  # drawn last: the other draws stay those of exposure "none"
        lights, world_strength = expose(lights, world_strength, _uniform(rng, light_cfg["key"]))
    return SamplePlan(index, object_id, view, seed, split, world_from_object, world_from_camera, lights, material,
                      world_strength, background_id, render_seed, attempt)


#: Radiant intensity towards the light's target per watt, W/sr (Cycles: a point or spot light of power P emits
#: P / 4 pi per steradian, a one-sided area light P / pi along its normal); a sun's power is its irradiance.
INTENSITY_PER_W = {"point": 1 / (4 * np.pi), "spot": 1 / (4 * np.pi), "area": 1 / np.pi}


def white_radiance(lights: list[dict], world_strength: float, point=(0.0, 0.0, 0.0)) -> np.ndarray:
    """(3,) float64 linear RGB radiance of a white Lambertian surface at ``point`` (m) that faces every light
    at once and sees the whole uniform white world: an upper bound on any diffuse surface there.

    Irradiance from a light of power P at distance d is ``INTENSITY_PER_W[type] * P / d^2`` (a sun: P), a
    Lambertian surface of albedo 1 reflects ``E / pi``, and a world of strength s adds s.
    """
    out = np.full(3, float(world_strength))
    point = np.asarray(point, np.float64)
    for li in lights:
        if li["type"] == "sun":
            irradiance = li["intensity"]
        else:
            d2 = max(float(np.sum((np.asarray(li["position"]) - point) ** 2)), 1e-6)
            irradiance = INTENSITY_PER_W[li["type"]] * li["intensity"] / d2
        out += np.asarray(li["color"], np.float64) * irradiance / np.pi
    return out


def expose(lights: list[dict], world_strength: float, key: float) -> tuple[list[dict], float]:
    """The lights and world strength scaled together so that :func:`white_radiance` at the target (the world
    origin) peaks at ``key`` in its brightest channel (linear; 1 is the display's white).

    Scaling every emitter by one factor keeps what the draw randomised (the lights' number, colours, positions,
    balance and the world's share) and sets only the exposure, as a camera's would.
    """
    peak = float(white_radiance(lights, world_strength).max())
    f = key / peak if peak > 0 else 1.0
    return [{**li, "intensity": li["intensity"] * f} for li in lights], world_strength * f


@dataclass
class DistractorDraw:
    """The random numbers of one distractor; ``ClutterPlanner.place`` (``pipelines/clutter.py``) turns them into a
    pose.

    Attributes
    ----------
    object_u, rest_u : float in [0, 1)
        Picks the distractor's object from its source (``floor(object_u * n)``) and, on a support plane, its
        resting pose (by the poses' probabilities).
    rotation : (3, 3) float64
        Free rotation (no support plane).
    yaw : float
        Rotation about the plane normal on a support plane, radians.
    scale : float
        Uniform scale (``object_pose.scale``).
    front : bool
        In front of the target (between it and the camera, an occluder) or beside it (context).
    lateral : (2,) float64
        Offset across the view, in units of the summed bounding radii: ``[0, 1.2)`` times a unit direction for
        an occluder (0 = centred on the target, >= 1 = the bounding spheres' images just apart), ``[1, 2.5)``
        for context.
    depth_u : float in [0, 1)
        How far in front of (or, for context, behind or before) the target along the view.
    material : dict
        Appearance, drawn like the target's (``material`` ranges).
    """

    object_u: float
    rest_u: float
    rotation: np.ndarray
    yaw: float
    scale: float
    front: bool
    lateral: np.ndarray
    depth_u: float
    material: dict


@dataclass
class ClutterDraw:
    """One candidate placement of the clutter of a sample: the target's resting pose draw and its distractors.

    ``goal`` is the occluded fraction the placement search aims at, drawn uniformly in ``clutter.occlusion``;
    ``plane_hue`` the support plane's hue shift.
    """

    goal: float
    target_rest_u: float
    target_yaw: float
    plane_hue: float
    distractors: list[DistractorDraw]


def plan_clutter(config: dict, index: int, attempt: int, render_attempt: int, candidate: int) -> ClutterDraw:
    """Candidate ``candidate`` of the clutter of sample ``index`` (view ``attempt``, render ``render_attempt``).

    A pure function of the config and the four integers, like :func:`plan_sample`; it does not change the
    draws of the sample's plan, so a config with clutter shows the same views and lights as one without.
    The target's resting pose and ``goal`` depend only on the view and the render attempt, not on the
    candidate, so every candidate of one search aims at the same figure.
    """
    cl = config["clutter"]
    base = np.random.default_rng([config["seed"], STREAM_CLUTTER, index, attempt, render_attempt])
    goal = _uniform(base, cl["occlusion"])
    target_rest_u, target_yaw = float(base.uniform()), float(base.uniform(0, 2 * np.pi))
    plane_hue = float(base.uniform(-0.5, 0.5))
    mat_cfg = config["material"]
    rng = np.random.default_rng([config["seed"], STREAM_CLUTTER, index, attempt, render_attempt, candidate + 1])
    lo, hi = cl["distractors"]
    distractors = []
    for _ in range(int(rng.integers(lo, hi + 1))):
        front = bool(rng.uniform() < 0.5)
        angle = rng.uniform(0, 2 * np.pi)
        radius = rng.uniform(0.0, 1.2) if front else rng.uniform(1.0, 2.5)
        distractors.append(DistractorDraw(
            object_u=float(rng.uniform()), rest_u=float(rng.uniform()), rotation=_random_rotation(rng),
            yaw=float(rng.uniform(0, 2 * np.pi)), scale=_uniform(rng, config["object_pose"]["scale"]), front=front,
            lateral=radius * np.array([np.cos(angle), np.sin(angle)]), depth_u=float(rng.uniform()),
            material={k: _uniform(rng, mat_cfg[k]) for k in ("hue_shift", "value_scale", "roughness", "metallic")}))
    return ClutterDraw(goal, target_rest_u, target_yaw, plane_hue, distractors)
