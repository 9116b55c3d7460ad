"""Typed pipeline configuration: one dataclass per concern, loaded from YAML presets.

A preset is ``configs/<name>.yaml`` (installed as the package ``ecsv_recon_configs``) or
the path of any YAML file. Keys not given keep the dataclass defaults. Overrides
``section.key=value`` (from ``--set``) are parsed as YAML scalars and applied on top.
An unknown key or a value of the wrong type is a :class:`~ecsv_recon.errors.ConfigError`
naming the key and the file (or ``--set``).

``None`` for a size or range value means "derive it from the sequence" (see
:mod:`ecsv_recon.fusion.tsdf` for the rules; the summaries in ``RUN/stages/`` hold the
values derived). The ``ttt`` section is :class:`ecsv_recon.ttt.config.TTTConfig` itself
(plus ``enabled``): every value, default or not, is in ``RUN/config.yaml``.
"""

from __future__ import annotations

import copy
import dataclasses
import importlib.resources
import numbers
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Union

import yaml

from .errors import ConfigError
from .ttt.config import TTTConfig


@dataclass
class IngestConfig:
    """Which frames to read and at what size they are processed."""

    layout: str | None = None
    """Force a reader layout (kitti, plain, euroc, generic, video); None detects it."""
    start: int = 0
    """First frame index."""
    end: int | None = None
    """One past the last frame index (None = to the end)."""
    stride: int = 1
    """Take every stride-th frame."""
    width: int | None = None
    """Processing width in pixels (None: from ``height`` and the source aspect, or from
    ``max_pixels``). Depth, TTT and fusion run at this size."""
    height: int | None = None
    """Processing height in pixels (None: from ``width`` and the source aspect, or from ``max_pixels``)."""
    max_pixels: int | None = 43008
    """Without width and height: the source size scaled down, aspect kept, to at most this many
    pixels (43008 = 384 x 112, the paper's KITTI working area, where TTT takes 2-11 s per frame
    on the shared 2-core VM, by its load); None keeps the source size."""
    no_ttt_size: str = "max_pixels"
    """Without TTT (and without width and height): ``max_pixels`` (default) works at the TTT size
    as above; ``disparity`` picks a larger size from the clip's near-surface disparity
    (:func:`ecsv_recon.pipeline.sizing.size_without_ttt`), up to ``no_ttt_max_pixels``: better
    on rooms, not robust on streets (docs/backbone.md, "Processing size without TTT")."""
    no_ttt_max_pixels: int | None = 320000
    """Pixel budget of a run without TTT under ``no_ttt_size: disparity`` (None: up to the source size)."""


@dataclass
class PosesConfig:
    """Camera poses."""

    backend: str = "orbslam3"
    """orbslam3, colmap-rig, colmap, gt (the sequence's ground truth) or file (``file``)."""
    file: str | None = None
    """Trajectory file (TUM, KITTI or EuRoC; camera-to-world of the left camera) for backend file."""
    source_resolution: bool = True
    """Estimate poses on the source-resolution frames (True) or on the processing-size ones."""
    options: dict[str, Any] = field(default_factory=dict)
    """Extra keyword arguments passed to the pose backend."""


@dataclass
class FlowConfig:
    """Optical flow between the frame pairs TTT uses (computed by the TTT module)."""

    enabled: bool = True


@dataclass
class DepthConfig:
    """Initial stereo depth."""

    backend: str = "auto"
    """auto (compact when TTT runs, compact-sgbm without it: :func:`resolve_backend`), compact (the
    shipped net TTT adapts), compact-sgbm (SGBM with a learned correction, shipped; the better
    depth without TTT), psmnet (bring weights), sgbm (OpenCV semi-global matching, no TTT) or gt
    (the sequence's GT depth, for evaluation)."""
    weights: str | None = None
    """Network weights file (None = the backbone's default)."""
    num_disparities: int = 64
    """SGBM disparity search range in pixels (rounded up to a multiple of 16)."""
    block_size: int = 5
    """SGBM matching block size (odd)."""
    min_depth: float = 0.1
    """Depths below this (metres) are dropped."""


@dataclass
class TTTSection(TTTConfig):
    """Test-time training: ``enabled`` and every setting of :class:`ecsv_recon.ttt.config.TTTConfig`
    (defaults included, so they are in ``config.yaml`` and in the ``ttt`` stage's key).
    ``size`` None is the processing size of the run; ``device`` is the networks' device."""

    enabled: bool = True

    def trainer_config(self) -> TTTConfig:
        """The trainer's settings (this section without ``enabled``), validated."""
        return TTTConfig(**{f.name: getattr(self, f.name) for f in dataclasses.fields(TTTConfig)}).validate()


@dataclass
class ConsistencyConfig:
    """Multi-view geometric consistency check (see :mod:`ecsv_recon.fusion.consistency`)."""

    neighbours: int = 4
    """K: number of nearest frames (by frame index) each frame is checked against (0: no check,
    every pixel with depth is kept)."""
    min_views: int = 2
    """k: a pixel is kept when at least this many neighbours agree."""
    rel_tol: float = 0.03
    """Depths agree when ``|D_proj - D_nb| <= rel_tol * D_nb``."""
    max_depth: float | None = None
    """Pixels beyond this depth are dropped (None = fusion's depth_max)."""
    cloud_stride: int = 1
    """Pixel stride for ``cloud.ply`` (2 keeps a quarter of the kept pixels)."""


@dataclass
class FusionConfig:
    """TSDF fusion in an Open3D VoxelBlockGrid."""

    voxel_size: float | None = None
    """Voxel edge in metres (None: max(1 cm, depth_max / 256, median depth / focal))."""
    trunc_voxels: float = 4.0
    """Truncation distance in voxels."""
    depth_min: float = 0.1
    """Depths below this (metres) are not integrated."""
    depth_max: float | None = None
    """Depths beyond this are not integrated (None: where a 0.25 px disparity error is
    ``max_rel_error`` of depth, ``f*B*max_rel_error/0.25``, at least the depth of
    ``scene_share`` of the pixels, capped by the 98th percentile of all the final depth; an
    explicit ``consistency.max_depth`` is taken as it is)."""
    max_rel_error: float = 0.05
    """Relative depth error accepted at depth_max for a 0.25 px disparity error (see depth_max)."""
    scene_share: float = 0.75
    """The derived depth_max is never below the depth within which this share of the final
    depth lies, up to twice the error rule's depth (0: the rule alone, the default before
    session 12). 0.75 gives a short-baseline room its far walls (F-score at 10 cm 0.37-0.53
    -> 0.72-0.79 on three synthetic rooms, streets unchanged, a 160x120 clip 0.55 -> 0.57);
    docs/pipeline.md, Fusion."""
    use_consistency: bool = True
    """Integrate only pixels kept by the consistency check."""
    weight_threshold: float = 0.5
    """Minimum integration weight (observations) of a surface voxel in mesh extraction; 0.5 keeps
    surfaces seen once (the consistency masks already demand multi-view agreement)."""
    min_component_share: float = 0.002
    """Remove connected mesh pieces with fewer triangles than this share of the largest."""
    min_component_triangles: int = 50
    """Remove pieces with fewer triangles than this (whichever threshold is larger)."""
    block_resolution: int = 8
    """Voxels per block edge. Every voxel of a touched block is updated, so smaller blocks
    waste less work near thin surfaces: 8 integrates about 2x faster than Open3D's usual 16
    at the same accuracy; 4 is faster still but loses triangles at block borders."""
    block_count: int = 4000
    """Initial hash-map capacity in blocks (8^3 blocks: 10 kB each; grows as needed)."""
    device: str = "cpu"
    """cpu or cuda (the grid's Open3D device)."""


@dataclass
class ExportConfig:
    """Files written for other tools."""

    mesh_formats: list[str] = field(default_factory=lambda: ["ply"])
    """Mesh files: any of ply, obj, glb."""
    depth: bool = True
    """Per-frame depth files of the final depth in ``export/depth/`` (EXR with the left-right
    confidence, 16-bit mm PNG, PFM disparity, preview; named by source frame index)."""
    depth_resolution: str = "source"
    """Grid of the exported depth: ``source`` (the plate's own pixels; upsampled from the
    processing size with the source image as guide, and for a rig rectified on the fly
    brought back onto the raw, distorted left camera), ``rectified`` (the rectified left
    camera at the source size) or ``processing``."""
    stereo_guide: bool = True
    """On the source grid, let SGBM's matches on the source-size pair place the depth edges
    (:func:`ecsv_recon.export.upsample.stereo_inverse_depth`); false: the source image alone
    guides the upsampling (the export until session 18)."""
    depth_npy: bool = False
    """Also write ``export/depth/SSSSSS.npy`` (float32 metres)."""
    min_confidence: float = 0.0
    """Pixels whose left-right confidence is below this are written as holes (depth 0, and
    so no PFM disparity) in every depth file; 0 (default) keeps the depth dense, occlusions
    and sky included, with their low confidence in the EXR only."""
    images: bool = True
    """Write ``export/images/SSSSSS.png``: the left frames on the exported depth's grid,
    the images that ``transforms.json`` and the COLMAP model then name (with ``export.depth``)."""
    colmap: bool = True
    colmap_max_points: int = 500_000
    """At most this many consistent-cloud points go into ``points3D.txt`` (uniform sample)."""
    nerfstudio: bool = True
    report: bool = True
    depth_previews: int = 4
    """Frames shown in the report's depth previews."""


@dataclass
class Config:
    """The whole pipeline configuration."""

    ingest: IngestConfig = field(default_factory=IngestConfig)
    poses: PosesConfig = field(default_factory=PosesConfig)
    flow: FlowConfig = field(default_factory=FlowConfig)
    depth: DepthConfig = field(default_factory=DepthConfig)
    ttt: TTTSection = field(default_factory=TTTSection)
    consistency: ConsistencyConfig = field(default_factory=ConsistencyConfig)
    fusion: FusionConfig = field(default_factory=FusionConfig)
    export: ExportConfig = field(default_factory=ExportConfig)
    preset: str = "default"
    """Name (or path) of the preset this config came from."""


SECTIONS = tuple(f.name for f in dataclasses.fields(Config) if f.name != "preset")


def preset_names() -> list[str]:
    """Names of the bundled presets (``configs/*.yaml``)."""
    root = importlib.resources.files("ecsv_recon_configs")
    return sorted(p.name[:-5] for p in root.iterdir() if p.name.endswith(".yaml"))


def preset_path(name_or_path: str | Path) -> Path:
    """Path of a bundled preset by name, or the given YAML path."""
    p = Path(name_or_path)
    if p.suffix in (".yaml", ".yml") or p.exists():
        if not p.is_file():
            raise ConfigError("config file not found", p)
        return p
    root = importlib.resources.files("ecsv_recon_configs")
    cand = root / f"{name_or_path}.yaml"
    if not cand.is_file():
        raise ConfigError(
            f"unknown config preset '{name_or_path}' (bundled: {', '.join(preset_names())}; or give a .yaml path)"
        )
    return Path(str(cand))


def load_config(preset: str | Path | None = None, overrides: list[str] | None = None,
                overrides_source: str = "override") -> Config:
    """Defaults, then the preset file (name or path), then ``key=value`` overrides
    (``overrides_source`` names where they came from in error messages, e.g. a CLI flag).

    Raises:
        ConfigError: unreadable YAML, unknown key, wrong type (naming key and source).
    """
    cfg = Config()
    if preset is not None:
        path = preset_path(preset)
        try:
            data = yaml.safe_load(path.read_text(encoding="utf-8")) or {}
        except UnicodeDecodeError:
            raise ConfigError("not a text file (not UTF-8)", path) from None
        except OSError as exc:
            raise ConfigError(f"cannot be read ({exc.strerror or exc})", path) from None
        except yaml.YAMLError as exc:
            raise ConfigError(f"not valid YAML ({str(exc).splitlines()[0]})", path) from None
        if not isinstance(data, dict):
            raise ConfigError("a config file must be a YAML mapping of sections", path)
        data.pop("preset", None)
        cfg = merge(cfg, data, source=str(path))
        cfg.preset = str(preset)
    from_file = copy.deepcopy(cfg)
    for item in overrides or []:
        cfg = apply_override(cfg, item, overrides_source)
    try:
        return check_config(resolve_backend(cfg))
    except ConfigError as exc:
        if exc.path is not None:
            raise
        try:  # name where the bad value came from: the file's settings alone pass, so an override
            check_config(resolve_backend(from_file))
            source = overrides_source if overrides else None
        except ConfigError:
            source = str(preset_path(preset)) if preset is not None else None
        raise ConfigError(exc.message, source) from None


def check_config(cfg: Config) -> Config:
    """``cfg`` (unchanged) if its settings are in range and its names known, else a ConfigError
    naming the key. The one validation of a config: :func:`load_config` and
    :func:`ecsv_recon.pipeline.runner.run_pipeline` call it, so a bad setting fails before any
    stage runs, from the CLI as from Python (an audit found some failing only in their stage,
    after TTT, or with a traceback)."""
    for section in SECTIONS:  # a config made in Python has not been through merge's type checks
        obj = getattr(cfg, section)
        hints = typing.get_type_hints(type(obj))
        for f in dataclasses.fields(obj):
            check_type(getattr(obj, f.name), hints[f.name], f"{section}.{f.name}", None)
    try:
        cfg.ttt.trainer_config()
    except ConfigError as exc:  # its message names the setting without its section
        raise ConfigError(f"ttt.{exc.message}") from None
    _check_fusion(cfg.fusion)
    _check_settings(cfg)
    return cfg


MESH_FORMATS = ("ply", "obj", "glb")
EXPORT_GRIDS = ("source", "rectified", "processing")
DEVICES = ("cpu", "cuda")
POSE_BACKENDS = ("orbslam3", "colmap-rig", "colmap", "gt", "file")
NO_TTT_SIZES = ("disparity", "max_pixels")
BACKBONE_NAMES = ("compact", "compact-sgbm", "psmnet", "sgbm")
"""``ecsv_recon.depth.BACKBONES``' names, here without importing torch (a test keeps them equal);
``depth.backend`` may also be ``auto`` or ``gt`` (the clip's GT depth, for checks)."""
NON_LEARNED = ("gt", "sgbm")
"""Depth backends without weights: nothing for TTT to adapt."""


def _check_settings(cfg: Config) -> None:
    """Ranges and names of the sections other than ``ttt`` and ``fusion`` (:func:`check_config`)."""
    g, c, e = cfg.ingest, cfg.consistency, cfg.export
    at_least = {"ingest.start": (g.start, 0), "ingest.stride": (g.stride, 1), "ingest.end": (g.end, 0),
                "ingest.width": (g.width, 16), "ingest.height": (g.height, 16), "ingest.max_pixels": (g.max_pixels, 256),
                "ingest.no_ttt_max_pixels": (g.no_ttt_max_pixels, 256), "consistency.neighbours": (c.neighbours, 0),
                "consistency.min_views": (c.min_views, 1), "consistency.cloud_stride": (c.cloud_stride, 1)}
    for key, (v, low) in at_least.items():
        if v is not None and v < low:
            raise ConfigError(f"{key} must be >= {low}, not {v}")
    for key, v in {"consistency.rel_tol": c.rel_tol, "consistency.max_depth": c.max_depth}.items():
        if v is not None and not v > 0:
            raise ConfigError(f"{key} must be > 0, not {v}")
    if not 0 <= e.min_confidence < 1:
        raise ConfigError(f"export.min_confidence must be in [0, 1), not {e.min_confidence}")
    named = {"export.depth_resolution": ([e.depth_resolution], EXPORT_GRIDS),
             "export.mesh_formats": ([f.lower().lstrip(".") for f in e.mesh_formats], MESH_FORMATS),
             "depth.backend": ([cfg.depth.backend], ("auto", *BACKBONE_NAMES, "gt")),
             "poses.backend": ([cfg.poses.backend], POSE_BACKENDS),
             "ttt.device": ([cfg.ttt.device.split(":")[0].lower()], DEVICES),
             "fusion.device": ([cfg.fusion.device.split(":")[0].lower()], DEVICES)}
    for key, (values, known) in named.items():
        bad = [v for v in values if v not in known]
        if bad:
            raise ConfigError(f"{key}: unknown {bad[0]!r} (one of {', '.join(known)})")
    if not cfg.ttt.losses:
        raise ConfigError("ttt.losses is empty: TTT needs at least one loss (or turn it off: ttt.enabled=false)")
    if g.no_ttt_size not in NO_TTT_SIZES:
        raise ConfigError(f"ingest.no_ttt_size must be one of {', '.join(NO_TTT_SIZES)}, not {g.no_ttt_size!r}")
    if cfg.ttt.enabled and cfg.depth.backend in NON_LEARNED:
        raise ConfigError(f"depth.backend {cfg.depth.backend} has no weights for test-time training to adapt; "
                          "turn TTT off (--no-ttt, ttt.enabled=false) or choose a learned backbone")
    if cfg.poses.backend == "file" and not cfg.poses.file:
        raise ConfigError("poses.backend is file but poses.file is not set")


def _check_fusion(f: "FusionConfig") -> None:
    """A fusion setting out of range is a ConfigError naming the key, before any stage runs."""
    positive = {"voxel_size": f.voxel_size, "trunc_voxels": f.trunc_voxels, "max_rel_error": f.max_rel_error,
                "depth_max": f.depth_max}
    for key, v in positive.items():
        if v is not None and not v > 0:
            raise ConfigError(f"fusion.{key} must be > 0, not {v}")
    if f.depth_min < 0:
        raise ConfigError(f"fusion.depth_min must be >= 0, not {f.depth_min}")
    if f.depth_max is not None and f.depth_max <= f.depth_min:
        raise ConfigError(f"fusion.depth_max ({f.depth_max}) must exceed fusion.depth_min ({f.depth_min})")
    if not 0 <= f.scene_share <= 1:
        raise ConfigError(f"fusion.scene_share must be in [0, 1], not {f.scene_share}")


BACKBONE_WITH_TTT, BACKBONE_WITHOUT_TTT = "compact", "compact-sgbm"


def resolve_backend(cfg: Config) -> Config:
    """``depth.backend: auto`` made concrete (in place; returns ``cfg``): the compact net when TTT
    runs (the network it adapts), ``compact-sgbm`` without TTT, whose zero-shot depth is better
    (docs/backbone.md: on real pairs 0.89 against 2.47 px EPE; on a synthetic 640x480 room AbsRel
    0.034 against 0.107) but which TTT can hardly move. Stage keys and ``config.yaml`` see the
    concrete name."""
    if cfg.depth.backend == "auto":
        cfg.depth.backend = BACKBONE_WITH_TTT if cfg.ttt.enabled else BACKBONE_WITHOUT_TTT
    return cfg


def apply_override(cfg: Config, item: str, source: str = "override") -> Config:
    """Apply one ``section.key=value`` override (value parsed as YAML)."""
    if "=" not in item:
        raise ConfigError(f"override '{item}' must look like section.key=value", source)
    key, raw = item.split("=", 1)
    key = key.strip()
    value = _parse_scalar(raw)
    parts = key.split(".")
    if len(parts) < 2:
        raise ConfigError(f"override key '{key}' must be section.key (e.g. fusion.voxel_size)", source)
    nested: Any = value
    for p in reversed(parts):
        nested = {p: nested}
    return merge(cfg, nested, source=source)


def _parse_scalar(raw: str) -> Any:
    """``--set`` value: int, then float (``1e-4``, which YAML 1.1 reads as a string), then YAML."""
    text = raw.strip()
    if not text:
        return None
    for conv in (int, float):
        try:
            return conv(text)
        except ValueError:
            pass
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError:
        return raw


def merge(cfg: Config, data: dict, source: str) -> Config:
    """A new config with ``data`` (nested mapping by section) applied; type-checked."""
    out = dataclasses.replace(cfg)
    for section, values in data.items():
        if section not in SECTIONS:
            raise ConfigError(f"unknown section '{section}' (known: {', '.join(SECTIONS)})", source)
        if values is None:
            continue
        if not isinstance(values, dict):
            raise ConfigError(f"section '{section}' must be a mapping", source)
        setattr(out, section, _merge_section(getattr(out, section), values, section, source))
    return out


def _merge_section(obj: Any, values: dict, section: str, source: str) -> Any:
    hints = typing.get_type_hints(type(obj))
    names = {f.name for f in dataclasses.fields(obj)}
    updates = {}
    for key, value in values.items():
        full = f"{section}.{key}"
        if key not in names:
            raise ConfigError(f"unknown key '{full}' (known: {', '.join(sorted(names))})", source)
        updates[key] = check_type(value, hints[key], full, source)
    return dataclasses.replace(obj, **updates)


def check_type(value: Any, tp: Any, key: str, source: str) -> Any:
    """Return ``value`` (ints promoted to float where a float is expected) or raise ConfigError."""
    origin = typing.get_origin(tp)
    if tp is Any:
        return value
    if origin in (Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return check_type(value, a, key, source)
            except ConfigError as exc:
                errors.append(exc)
        raise ConfigError(f"'{key}' must be {_type_name(tp)}, got {value!r}", source)
    if origin is list:
        (inner,) = typing.get_args(tp) or (Any,)
        if not isinstance(value, list):
            raise ConfigError(f"'{key}' must be a list, got {value!r}", source)
        return [check_type(v, inner, key, source) for v in value]
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"'{key}' must be a mapping, got {value!r}", source)
        return dict(value)
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"'{key}' must be a list, got {value!r}", source)
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(check_type(v, args[0], key, source) for v in value)
        if len(args) != len(value):
            raise ConfigError(f"'{key}' must have {len(args)} items, got {value!r}", source)
        return tuple(check_type(v, a, key, source) for v, a in zip(value, args))
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"'{key}' must be true or false, got {value!r}", source)
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, numbers.Real):
            raise ConfigError(f"'{key}' must be a number, got {value!r}", source)
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, numbers.Integral):
            raise ConfigError(f"'{key}' must be an integer, got {value!r}", source)
        return int(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"'{key}' must be a string, got {value!r}", source)
        return value
    if isinstance(tp, type) and not isinstance(value, tp):
        raise ConfigError(f"'{key}' must be {_type_name(tp)}, got {value!r}", source)
    return value


def _type_name(tp: Any) -> str:
    if typing.get_origin(tp) in (Union, types.UnionType):
        names = [_type_name(a) for a in typing.get_args(tp) if a is not type(None)]
        null = " or null" if type(None) in typing.get_args(tp) else ""
        return " or ".join(names) + null
    if typing.get_origin(tp) is list:
        return "a list"
    if isinstance(tp, type):
        return {"int": "an integer", "float": "a number", "str": "a string", "bool": "true or false"}.get(
            tp.__name__, tp.__name__
        )
    return str(tp).replace("typing.", "")


def to_dict(cfg: Config) -> dict:
    """Plain-data form of a config (what ``config.yaml`` in a run dir holds; tuples as lists)."""
    return _plain(dataclasses.asdict(cfg))


def _plain(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    return x


def from_dict(data: dict, source: str) -> Config:
    """Inverse of :func:`to_dict` (type-checked)."""
    data = dict(data)
    preset = data.pop("preset", "default")
    cfg = merge(Config(), data, source)
    cfg.preset = str(preset)
    return cfg


def dump_yaml(cfg: Config) -> str:
    """YAML text of :func:`to_dict`."""
    return yaml.safe_dump(to_dict(cfg), sort_keys=False)
