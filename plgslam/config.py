"""Configuration: frozen dataclasses, read from YAML (with ``inherit_from``) and ``key=value`` overrides.

Unknown or mistyped keys are an error that suggests the closest valid key.
"""
from __future__ import annotations

import difflib
import math
import pathlib
from dataclasses import dataclass, field as dc_field, fields, is_dataclass, replace

import yaml


@dataclass(frozen=True)
class FieldConfig:
    """The local scene representation (PLGSLAM Sec. 3.2)."""
    geo_voxels: tuple = (0.24, 0.06)      #: geometry plane spacing per level (m)
    app_voxels: tuple = (0.24, 0.03)      #: appearance plane spacing per level (m)
    channels: int = 32                    #: feature channels per plane
    oneblob_bins: int = 16                #: one-blob bins per coordinate
    joint_encoding: bool = True           #: False: tri-planes only (ablation)
    hidden: int = 32                      #: hidden units of both decoders
    layers: int = 2                       #: hidden layers of both decoders
    latent: int = 15                      #: geometry latent passed to the colour decoder
    beta_init: float = 0.1                #: initial sharpness of the SDF density
    truncation: float = 0.06              #: SDF truncation (m)
    feature_std: float = 0.01             #: initial feature standard deviation


@dataclass(frozen=True)
class RenderConfig:
    n_stratified: int = 32                #: stratified samples per ray on [near, far]
    n_surface: int = 8                    #: extra samples per ray around the observed depth
    surface_band: float = 0.03            #: half width of the surface sample band (m)
    near: float = 0.05                    #: ray start (m)
    far_factor: float = 1.2               #: stratified samples end at far_factor * depth


@dataclass(frozen=True)
class LossConfig:
    color: float = 5.0                    #: colour loss weight
    depth: float = 1.0                    #: depth loss weight
    sdf_center: float = 200.0             #: |D - z| <= 0.4 tr
    sdf_tail: float = 10.0                #: 0.4 tr < |D - z| <= tr
    free_space: float = 10.0              #: free-space loss weight (samples before the truncation band)
    smooth: float = 0.001                 #: feature smoothness loss weight
    smooth_region: int = 16               #: texels per side of the smoothness region


@dataclass(frozen=True)
class TrackingConfig:
    iters: int = 10                       #: optimisation iterations per frame
    max_iters: int = 0                    #: > iters: go on in blocks of iters while the pose still moves, up to this (0: off)
    pixels: int = 1000                    #: rays sampled per iteration
    warmup_frames: int = 0                #: the first N frames (a young map): warmup_iters iterations, no SDF terms
    warmup_iters: int = 40                #: iterations per frame during the warm-up frames
    lr_rot: float = 2e-3                  #: rotation learning rate
    lr_trans: float = 2e-3                #: translation learning rate
    lr_final: float = 1.0                 #: learning rates fall geometrically to this fraction over a block (1: constant)
    border: int = 8                       #: pixels ignored at the image border
    robust_k: float = 10.0                #: drop pixels whose depth error > k * median
    use_sdf_losses: bool = True           #: also the SDF centre/tail and free-space terms
    min_valid_fraction: float = 0.05      #: fewer valid depth pixels: tracking failure
    min_known_fraction: float = 0.05      #: fewer rays ending in mapped space: tracking failure
    max_step_trans: float = 0.15          #: a larger correction of the prediction (m) is a failure
    max_step_rot: float = 0.3             #: likewise for rotation (rad)
    const_velocity: bool = True           #: predict each pose by the last motion (else the last pose)
    cuda_graph: bool = True               #: on CUDA, replay the odometry and the refinement as captured CUDA graphs
    odometry: bool = True                 #: dense RGB-D odometry (ICP + photometric) before the rendering refinement
    odometry_iters: tuple = (10, 6, 4)    #: Gauss-Newton steps per pyramid level, coarsest first
    odometry_weight_photo: float = 1.0    #: weight of the photometric term (both residuals over their estimated noise)
    odometry_huber_k: float = 1.345       #: Huber threshold of both odometry residuals, in units of their noise
    odometry_depth_noise: float = 1.58    #: depth noise growth: 1 + this x (z - 0.4 m)^2 (Kinect-type sensors; 0: flat)
    odometry_noise_floor: tuple = (0.0005, 0.0039)  #: smallest estimated noise (m near range, intensity): the sensor's precision
    odometry_max_dist: float = 0.07       #: odometry association distance (m)
    odometry_min_eig_ratio: float = 1e-4  #: smaller lambda_min / lambda_max of the normal equations: degenerate view
    odometry_min_inliers: float = 0.3     #: a smaller share of the frame's points associated: odometry failure
    odometry_keyframe_trans: float = 0.05 #: a new odometry reference frame when the camera moved this far from it (m)
    odometry_keyframe_rot: float = 0.1    #: likewise for rotation (rad)
    refine_iters: int = 10                #: rendering-loss iterations after a successful odometry (0: none)

    def __post_init__(self):
        if self.iters < 1 or self.max_iters < 0:
            raise ConfigError(f"tracking.iters must be >= 1 and tracking.max_iters >= 0, "
                              f"got {self.iters} and {self.max_iters}")
        if not 0 < self.lr_final <= 1:
            raise ConfigError(f"tracking.lr_final must be in (0, 1], got {self.lr_final}")
        if self.refine_iters < 0 or not self.odometry_iters or any(int(n) < 0 for n in self.odometry_iters):
            raise ConfigError(f"tracking.refine_iters and tracking.odometry_iters must be >= 0, "
                              f"got {self.refine_iters} and {list(self.odometry_iters)}")
        if not self.odometry_huber_k > 0 or not self.odometry_depth_noise >= 0:
            raise ConfigError(f"tracking.odometry_huber_k must be > 0 and tracking.odometry_depth_noise >= 0, "
                              f"got {self.odometry_huber_k} and {self.odometry_depth_noise}")
        if len(self.odometry_noise_floor) != 2 or not all(float(f) > 0 for f in self.odometry_noise_floor):
            raise ConfigError(f"tracking.odometry_noise_floor must be two numbers > 0 (m, intensity), "
                              f"got {list(self.odometry_noise_floor)}")


@dataclass(frozen=True)
class MappingConfig:
    every: int = 4                        #: map every N frames
    iters: int = 15                       #: optimisation iterations per mapped frame
    pixels: int = 2000                    #: rays sampled per iteration
    first_iters: int = 100                #: iterations on the first frame
    keyframe_every: int = 4               #: every N-th frame becomes a keyframe
    window: int = 10                      #: keyframes per local BA window
    lr_features: float = 0.01             #: tri-plane feature learning rate
    lr_decoders: float = 0.005            #: decoder learning rate
    lr_beta: float = 0.001                #: SDF density sharpness learning rate
    lr_pose: float = 1e-3                 #: keyframe pose updates (rotation and translation)
    optimize_poses: bool = True           #: local BA (poses with the map)
    bounds_margin: float = 1.0            #: metres added around observed points
    grow_slack: float = 0.5               #: a growing side of the box goes this much further (m)
    final_iters: int = 300                #: after the last frame, train the youngest submap this many more iterations
    cuda_graph: bool = True               #: on CUDA, replay each BA iteration's loss and backward as a captured CUDA graph

    def __post_init__(self):
        if self.grow_slack < 0:
            raise ConfigError(f"mapping.grow_slack must be >= 0 metres, got {self.grow_slack}")
        if self.final_iters < 0:
            raise ConfigError(f"mapping.final_iters must be >= 0, got {self.final_iters}")


@dataclass(frozen=True)
class SubmapConfig:
    """Progressive local submaps (PLGSLAM Sec. 3.1)."""
    enabled: bool = True                  #: False: one map that grows with the scene (ablation)
    size: float = 4.0                     #: edge of a submap's core box around its first camera (m)
    margin: float = 1.5                   #: the field box extends this far beyond the core (overlap)
    max_margin: float = 8.0               #: the active box grows to observed points up to this far beyond the core (m)
    hysteresis: float = 0.3               #: leave the core by this much before switching
    init_iters: int = 200                 #: iterations that train a new submap on overlapping frames
    init_frames: int = 8                  #: keyframes (most recent, inside the new box) it trains on
    inherit: bool = True                  #: a new submap starts from the decoders and overlapping features of the one left
    idw_power: float = 2.0                #: inverse-distance weight exponent of the fusion
    unseen_weight: float = 1e-3           #: fusion trust where a submap saw only free space (squared where it saw nothing)
    shared_window: bool = True            #: local BA may also draw (fixed) keyframes of other submaps in the active box
    spill: bool = True                    #: a frozen submap not in use lives in a file, not in host memory
    spill_dir: str = ""                   #: where the run's spill folder goes ("": the system's temporary folder)

    def __post_init__(self):
        if not 0 < self.unseen_weight <= 1:
            raise ConfigError(f"submaps.unseen_weight must be in (0, 1], got {self.unseen_weight}")


@dataclass(frozen=True)
class GlobalBAConfig:
    """Global bundle adjustment over the whole keyframe database (PLGSLAM Sec. 3.4)."""
    enabled: bool = True                  #: False: local BA only (ablation)
    every_keyframes: int = 10             #: run after this many new keyframes (and on a switch)
    iters: int = 20                       #: iterations per global BA call
    keyframes: int = 12                   #: keyframes drawn at random from the whole database
    max_submaps: int = 3                  #: submaps one call may touch (on the device together)
    pixels: int = 2000                    #: rays sampled per iteration
    optimize_poses: bool = True           #: False: keyframe poses stay as tracked (the maps alone optimised)
    lr_pose: float = 5e-4                 #: keyframe pose learning rate
    lr_map_scale: float = 0.5             #: map learning rates times this during global BA
    warp_color: float = 0.5               #: neural warping colour loss weight
    warp_depth: float = 0.5               #: neural warping depth loss weight
    reprojection: float = 0.01            #: SIFT reprojection loss weight (pixels^2)
    sift_features: int = 500              #: SIFT keypoints per keyframe
    final_rounds: int = 10                #: global BA calls after the last frame (SLAM.finish; 0: none)

    def __post_init__(self):
        if self.final_rounds < 0:
            raise ConfigError(f"global_ba.final_rounds must be >= 0, got {self.final_rounds}")


@dataclass(frozen=True)
class MeshConfig:
    voxel: float = 0.02                   #: marching cubes spacing (m); finer gains < 1 % (docs/benchmarks.md)
    visibility: bool = True               #: mesh only space seen by a keyframe
    surface_share: float = 0.5            #: ... and where submaps that saw a surface carry this share of the fusion

    def __post_init__(self):
        if not 0 <= self.surface_share <= 1:
            raise ConfigError(f"mesh.surface_share must be in [0, 1], got {self.surface_share}")


@dataclass(frozen=True)
class SLAMConfig:
    field: FieldConfig = dc_field(default_factory=FieldConfig)
    render: RenderConfig = dc_field(default_factory=RenderConfig)
    loss: LossConfig = dc_field(default_factory=LossConfig)
    tracking: TrackingConfig = dc_field(default_factory=TrackingConfig)
    mapping: MappingConfig = dc_field(default_factory=MappingConfig)
    submaps: SubmapConfig = dc_field(default_factory=SubmapConfig)
    global_ba: GlobalBAConfig = dc_field(default_factory=GlobalBAConfig)
    mesh: MeshConfig = dc_field(default_factory=MeshConfig)
    backend: str = "auto"                 #: kernel backend: auto | torch | warp | taichi
    device: str = "auto"                  #: auto (cuda if present) | cpu | cuda
    mode: str = "auto"                    #: auto (threaded on CUDA, else sequential) | sequential | threaded
    mapping_queue: int = 8                #: threaded mode: frames tracking may run ahead of mapping
    seed: int = 0                         #: random seed of sampling and initialisation
    reuse_host_memory: bool = True        #: glibc keeps freed host memory for torch's large CPU tensors (no page faults)

    def __post_init__(self):
        if self.mode not in MODES:
            raise ConfigError(f"mode must be one of {' | '.join(MODES)}, got {self.mode!r}"
                              f"{_suggest(str(self.mode), MODES)}")
        if self.mapping_queue < 1:
            raise ConfigError(f"mapping_queue must be >= 1, got {self.mapping_queue}")
        check_ranges(self)


#: settings that must be > 0 (counts, intervals, sizes, spacings); every other number but ``seed``
#: must be finite and >= 0 (checked when a config is made, so a bad value stops before any work)
POSITIVE = {"field": "geo_voxels app_voxels channels oneblob_bins hidden truncation beta_init",
            "render": "n_stratified far_factor surface_band",
            "tracking": "pixels", "mapping": "every iters pixels keyframe_every window",
            "submaps": "size init_frames", "global_ba": "every_keyframes keyframes max_submaps pixels sift_features",
            "mesh": "voxel"}
#: settings that are fractions, in [0, 1]
FRACTIONS = {"tracking": "min_valid_fraction min_known_fraction"}


def check_ranges(cfg, prefix: str = "") -> None:
    """ConfigError naming the first number of ``cfg`` (a config dataclass) out of its range."""
    for f in fields(cfg):
        v, name = getattr(cfg, f.name), f"{prefix}{f.name}"
        if is_dataclass(v):
            check_ranges(v, name + ".")
            continue
        values = v if isinstance(v, tuple) else (v,)
        if name == "seed" or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in values):
            continue
        positive = f.name in POSITIVE.get(prefix[:-1], "").split()
        if not all(math.isfinite(x) and (x > 0 if positive else x >= 0) for x in values):
            raise ConfigError(f"{name} must be {'> 0' if positive else '>= 0'} and finite, got {v!r}")
        if f.name in FRACTIONS.get(prefix[:-1], "").split() and not all(x <= 1 for x in values):
            raise ConfigError(f"{name} must be in [0, 1], got {v!r}")


#: SLAMConfig.mode values. sequential: track then map each frame in the caller's thread (deterministic);
#: threaded: the caller tracks, a mapping thread maps (the paper's design)
MODES = ("auto", "sequential", "threaded")


class ConfigError(ValueError):
    """A configuration key or value that cannot be used."""


#: keys of experiments that measured no gain, taken out of the system (git history keeps them)
REMOVED = frozenset({
    "submaps.track_neighbours", "submaps.anchor", "submaps.anchor_points", "submaps.fused_mapping",
    "submaps.relocalise_iters", "submaps.loop_min", "submaps.loop_seen", "global_ba.fused",
    "global_ba.covisible", "global_ba.covisible_gap", "global_ba.covisible_overlap", "tracking_stream",
    "tracking.odometry_reference", "tracking.odometry_model_level",
})


def _suggest(key: str, options) -> str:
    close = difflib.get_close_matches(key, list(options), n=1)
    return f" (did you mean {close[0]!r}?)" if close else ""


def _coerce(name: str, value, default):
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise ConfigError(f"{name} must be true or false, got {value!r}")
        return value
    if isinstance(default, (int, float)) and not isinstance(default, bool):
        if isinstance(value, str):                   # YAML 1.1 reads 1e-3 as a string
            try:
                value = float(value)
            except ValueError:
                pass
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{name} must be a number, got {value!r}")
        if isinstance(default, int) and not float(value).is_integer():
            raise ConfigError(f"{name} must be an integer, got {value!r}")
        return type(default)(value)
    if isinstance(default, tuple):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{name} must be a list, got {value!r}")
        return tuple(value)
    if isinstance(default, str) and not isinstance(value, str):
        raise ConfigError(f"{name} must be a string, got {value!r}")
    return value


def merge(cfg, updates: dict, prefix: str = ""):
    """A copy of dataclass ``cfg`` with the nested ``updates`` applied (validated)."""
    known = {f.name: f for f in fields(cfg)}
    changes = {}
    for key, value in updates.items():
        name = f"{prefix}{key}"
        if name in REMOVED:
            raise ConfigError(f"unknown config key {name!r}: that option was removed (it measured no gain)")
        if key not in known:
            raise ConfigError(f"unknown config key {name!r}{_suggest(key, known)}")
        current = getattr(cfg, key)
        if is_dataclass(current):
            if not isinstance(value, dict):
                raise ConfigError(f"{name} must be a mapping of its keys, got {value!r}")
            changes[key] = merge(current, value, name + ".")
        else:
            changes[key] = _coerce(name, value, current)
    return replace(cfg, **changes)


def _read_yaml(path: pathlib.Path, seen=()) -> dict:
    if not path.is_file():
        raise ConfigError(f"config file {path} does not exist")
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as e:
        raise ConfigError(f"config file {path} is not valid YAML: {e}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"config file {path} must hold a mapping at the top level")
    parent = data.pop("inherit_from", None)
    if parent is None:
        return data
    ppath = (path.parent / parent).resolve()
    if ppath in seen:
        raise ConfigError(f"config file {path} inherits from itself through {ppath}")
    return _deep_update(_read_yaml(ppath, seen + (path.resolve(),)), data)


def _deep_update(base: dict, top: dict) -> dict:
    out = dict(base)
    for k, v in top.items():
        out[k] = _deep_update(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def parse_overrides(items) -> dict:
    """``["mapping.iters=20", "backend=torch"]`` -> nested dict (values parsed as YAML)."""
    out: dict = {}
    for item in items or ():
        if "=" not in item:
            raise ConfigError(f"override {item!r} must look like key=value (e.g. mapping.iters=20)")
        key, raw = item.split("=", 1)
        node = out
        parts = key.strip().split(".")
        for p in parts[:-1]:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise ConfigError(f"override {item!r} conflicts with an earlier value for {p!r}")
        if isinstance(node.get(parts[-1]), dict):
            raise ConfigError(f"override {item!r} conflicts with earlier keys under {key!r}")
        node[parts[-1]] = yaml.safe_load(raw)
    return out


#: packaged presets, given by name where a config file is expected (``--config accurate``)
PRESETS = pathlib.Path(__file__).parent / "configs"


def preset_names() -> list[str]:
    return sorted(p.stem for p in PRESETS.glob("*.yaml"))


#: dataset formats (keys of ``plgslam.datasets.LOADERS``) and the preset a run on them gets when no
#: config is given: real depth sensors' and rendered (noise-free) depth's
DATA_PRESETS = {"tum": "real_depth", "scannet": "real_depth", "7scenes": "real_depth", "azure": "real_depth",
                "replica": "rendered_depth", "synthetic": "rendered_depth"}


def data_preset(fmt: str | None) -> str | None:
    """The preset for data of format ``fmt`` (None: the defaults)."""
    return DATA_PRESETS.get(fmt)


def config_path(path) -> pathlib.Path:
    """A YAML file's path, or the packaged preset of that name (see :data:`PRESETS`)."""
    p, preset = pathlib.Path(path), PRESETS / f"{path}.yaml"
    if p.is_file():
        return p
    if not p.suffix and len(p.parts) == 1 and preset.is_file():
        return preset
    raise ConfigError(f"config file {p} does not exist (or name a preset: {', '.join(preset_names())})")


def load_config(path=None, overrides=None, base: SLAMConfig | None = None) -> SLAMConfig:
    """SLAMConfig from an optional YAML file (or preset name) and ``key=value`` overrides."""
    cfg = base or SLAMConfig()
    if path is not None:
        cfg = merge(cfg, _read_yaml(config_path(path)))
    if overrides:
        cfg = merge(cfg, overrides if isinstance(overrides, dict) else parse_overrides(overrides))
    return cfg


def to_dict(cfg) -> dict:
    """Plain nested dict (tuples as lists), for writing the resolved config."""
    out = {}
    for f in fields(cfg):
        v = getattr(cfg, f.name)
        out[f.name] = to_dict(v) if is_dataclass(v) else (list(v) if isinstance(v, tuple) else v)
    return out


def save_config(cfg: SLAMConfig, path) -> None:
    pathlib.Path(path).write_text(yaml.safe_dump(to_dict(cfg), sort_keys=False))


def resolve_device(name: str):
    """The torch.device of config ``device`` ('auto': CUDA where present)."""
    import torch
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    dev = torch.device(name)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise RuntimeError("config device='cuda' but no CUDA GPU is available; use device='cpu' or 'auto'")
    return dev


def threaded_mode(mode: str, device) -> bool:
    """Whether SLAMConfig ``mode`` means the threaded mode on ``device``."""
    return mode == "threaded" or (mode == "auto" and device.type == "cuda")
