"""Frozen configuration dataclasses and enums: the model, the cache policy, the camera cache."""
from __future__ import annotations

import dataclasses
import enum
import json
from typing import Any, Mapping, Sequence

from stac_jax.cache.temporal import ScoreDecay, SelectionMode  # noqa: F401  (re-exported: the ablation enums)
from stac_jax.cache.voxel import FullPolicy, MergeWeighting, pages_for_budget  # noqa: F401


class ModelKind(enum.Enum):
    """Which released wrapper a checkpoint comes from (one architecture, see architecture.md §0)."""

    STREAMVGGT = "streamvggt"
    STREAM3R = "stream3r"


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """Causal-VGGT hyper-parameters. Field names follow the fixtures' `meta.json` `config` keys."""

    embed_dim: int = 1024
    depth: int = 24
    num_heads: int = 16
    enc_depth: int = 24
    enc_heads: int = 16
    num_register_tokens: int = 4
    dpt_features: int = 256
    dpt_out_channels: tuple[int, ...] = (256, 512, 1024, 1024)
    dpt_layers: tuple[int, ...] = (4, 11, 17, 23)
    cam_trunk_depth: int = 4
    cam_heads: int = 16
    img_size: int = 518
    patch_size: int = 14
    mlp_ratio: float = 4.0
    rope_freq: float = 100.0
    cam_iterations: int = 4

    def __post_init__(self):
        object.__setattr__(self, "dpt_out_channels", tuple(int(c) for c in self.dpt_out_channels))
        object.__setattr__(self, "dpt_layers", tuple(int(c) for c in self.dpt_layers))
        if self.embed_dim % self.num_heads:
            raise ValueError(f"embed_dim {self.embed_dim} is not divisible by num_heads {self.num_heads}")
        if (self.embed_dim // self.num_heads) % 4:
            raise ValueError("head dim must be divisible by 4 for 2D RoPE")
        if self.embed_dim % self.enc_heads:
            raise ValueError(f"embed_dim {self.embed_dim} is not divisible by enc_heads {self.enc_heads}")
        if (2 * self.embed_dim) % self.cam_heads:
            raise ValueError(f"2*embed_dim is not divisible by cam_heads {self.cam_heads}")
        if len(self.dpt_layers) != 4 or len(self.dpt_out_channels) != 4:
            raise ValueError("dpt_layers and dpt_out_channels must have 4 entries")
        if any(not 0 <= i < self.depth for i in self.dpt_layers):
            raise ValueError(f"dpt_layers {self.dpt_layers} must index aggregator layers < depth {self.depth}")
        if self.rope_freq <= 0:
            raise ValueError("rope_freq must be > 0 (upstream crashes without RoPE)")

    @property
    def head_dim(self) -> int:
        return self.embed_dim // self.num_heads

    @property
    def patch_start_idx(self) -> int:
        return 1 + self.num_register_tokens

    def tokens_per_frame(self, height: int, width: int) -> int:
        """P = camera + registers + patches for an H×W frame."""
        return self.patch_start_idx + (height // self.patch_size) * (width // self.patch_size)

    @classmethod
    def released(cls) -> "ModelConfig":
        """The ~1B configuration of the released StreamVGGT and STream3R checkpoints."""
        return cls()

    @classmethod
    def tiny(cls) -> "ModelConfig":
        """The configuration of the bundled tiny fixture models."""
        return cls(embed_dim=64, depth=4, num_heads=4, enc_depth=2, enc_heads=4, dpt_features=32,
                   dpt_out_channels=(16, 32, 64, 64), dpt_layers=(0, 1, 2, 3), cam_trunk_depth=2, cam_heads=4)

    _JSON_KEYS = ("embed_dim", "depth", "num_heads", "enc_depth", "enc_heads", "num_register_tokens",
                  "dpt_features", "dpt_out_channels", "dpt_layers", "cam_trunk_depth", "cam_heads",
                  "img_size", "patch_size")

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "ModelConfig":
        """From a `meta.json` `config` object (or a full meta.json that holds one)."""
        if "config" in d and isinstance(d["config"], Mapping):
            d = d["config"]
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"unknown model config keys: {unknown}")
        return cls(**dict(d))

    @classmethod
    def from_json(cls, path) -> "ModelConfig":
        try:
            with open(path) as f:
                d = json.load(f)
        except (OSError, json.JSONDecodeError) as e:
            raise ValueError(f"cannot read model config {path}: {e}") from e
        if not isinstance(d, Mapping):
            raise ValueError(f"model config {path} is not a JSON object")
        return cls.from_dict(d)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["dpt_out_channels"] = list(self.dpt_out_channels)
        d["dpt_layers"] = list(self.dpt_layers)
        return d


class CachePolicy(enum.Enum):
    FULL = "full"
    WINDOW = "window"
    STAC = "stac"


class CameraCacheMode(enum.Enum):
    """How the camera head caches its 4 refinement iterations (architecture.md §2.2)."""

    PER_ITERATION = "per_iteration"  # one cache per (iteration, layer): equals the causal forward, STream3R
    SHARED = "shared"  # one cache per layer shared by the iterations: upstream StreamVGGT.inference


@dataclasses.dataclass(frozen=True)
class StacOptions:
    """Every STAC default from the paper (Implementation Details) as a field, plus ablation switches."""

    gamma: float = 0.9  # score decay
    score_decay: ScoreDecay = ScoreDecay.PER_FRAME  # what one gamma decays: a frame (the paper; default since
    # session 26, by a registered rule: bench/RESULTS.md) or a step (a chunk: the authors' code, PER_STEP)
    voxel_size: float = 0.05  # in the model's point-map units
    merge_threshold: float = 0.8  # λ
    merged_per_voxel: int = 4  # |G|
    buffered_per_voxel: int = 8  # |E|
    retrieval_radius: int = 2  # in voxel sizes
    window_frames: int = 4  # s: 50% of the 8-frame budget
    anchor_frames: float = 2.0  # 25% of the budget, in frame-token units
    retrieval_frames: float = 2.0  # 25% of the budget, in frame-token units
    conf_threshold: float = 2.0  # point confidence needed to place a token in a voxel (authors' default)
    store_budget_bytes: int = 1_500_000_000  # voxel store budget: V = min(max_voxels, budget // bytes per voxel page)
    max_voxels: int = 4096  # cap on the voxel table V (binds for small models; the budget binds at the released size)
    when_full: FullPolicy = FullPolicy.EVICT_LRU  # store full: evict least recently used voxels (DROP_NEW: ablation)
    retrieval_voxels: int = 2048  # S: most neighbour voxels read per step (the lowest slots are kept beyond it)
    use_anchors: bool = True  # ablation AC
    use_spatial: bool = True  # ablation SC
    count_bias: bool = True  # ablation CB
    selection: SelectionMode = SelectionMode.TOP_K
    weighting: MergeWeighting = MergeWeighting.COSINE_EXP
    camera_frames: int = 256  # camera-head cache: frame 0 + the last camera_frames frames
    seed: int = 0  # for random selection
    chunk_size: int = 4  # frames per step when the Session's chunk_size is left as None (ablation CO: 1)
    revisit_frames: int = 30  # stat `revisit_tokens`: retrieved tokens of voxels first seen > this many frames ago

    def __post_init__(self):
        if not 0.0 < self.gamma <= 1.0:
            raise ValueError(f"gamma must be in (0, 1], got {self.gamma}")
        if not isinstance(self.score_decay, ScoreDecay):
            raise TypeError(f"score_decay must be a ScoreDecay (e.g. ScoreDecay.PER_FRAME), got {self.score_decay!r}")
        if self.voxel_size <= 0:
            raise ValueError(f"voxel_size must be > 0, got {self.voxel_size}")
        if self.merged_per_voxel < 2:
            raise ValueError("merged_per_voxel (|G|) must be >= 2: re-merging needs a second representative")
        for name in ("merged_per_voxel", "buffered_per_voxel", "window_frames", "max_voxels", "camera_frames",
                     "chunk_size", "store_budget_bytes", "retrieval_voxels"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.anchor_frames < 0 or self.retrieval_frames < 0 or self.retrieval_radius < 0:
            raise ValueError("anchor_frames, retrieval_frames and retrieval_radius must be >= 0")
        if int(self.revisit_frames) < 0:
            raise ValueError(f"revisit_frames must be >= 0, got {self.revisit_frames}")

    def voxel_slots(self, layers: int, heads: int, head_dim: int, dtype) -> int:
        """V: voxel pages (G + E entries in every layer and head) that `store_budget_bytes` buys, capped by
        `max_voxels`."""
        return min(self.max_voxels, pages_for_budget(self.store_budget_bytes, layers, heads, self.merged_per_voxel,
                                                     self.buffered_per_voxel, head_dim, dtype))

    def anchor_tokens(self, tokens_per_frame: int) -> int:
        """K: anchors kept per (layer, head); 0 when the anchor ablation is on."""
        return int(round(self.anchor_frames * tokens_per_frame)) if self.use_anchors else 0

    def retrieved_tokens(self, tokens_per_frame: int) -> int:
        """R: retrieved voxel tokens per (layer, head); 0 without the spatial cache."""
        return int(round(self.retrieval_frames * tokens_per_frame)) if self.use_spatial else 0


@dataclasses.dataclass(frozen=True)
class CacheConfig:
    """The global-attention cache policy. Build with `full()`, `window()` or `stac()`."""

    def default_chunk_size(self) -> int:
        """Frames per step when the caller does not say: STAC's chunk_size (4), else 1 (plain causal)."""
        return self.stac_options.chunk_size if self.policy is CachePolicy.STAC else 1


    policy: CachePolicy
    max_frames: int = 0  # FULL: capacity in frames
    size: int = 0  # WINDOW: frames kept besides frame 0
    stac_options: StacOptions | None = None

    @classmethod
    def full(cls, max_frames: int = 300) -> "CacheConfig":
        if max_frames < 1:
            raise ValueError("max_frames must be >= 1")
        return cls(CachePolicy.FULL, max_frames=int(max_frames))

    @classmethod
    def window(cls, size: int = 5) -> "CacheConfig":
        if size < 1:
            raise ValueError("window size must be >= 1")
        return cls(CachePolicy.WINDOW, size=int(size))

    @classmethod
    def stac(cls, **options) -> "CacheConfig":
        """STAC with the paper's defaults; any `StacOptions` field can be overridden (enums or their strings)."""
        enums = dict(selection=SelectionMode, weighting=MergeWeighting, when_full=FullPolicy, score_decay=ScoreDecay)
        options = {name: as_enum(enums[name], value) if name in enums else value for name, value in options.items()}
        return cls(CachePolicy.STAC, stac_options=StacOptions(**options))

    @classmethod
    def parse(cls, text: str, *, max_frames: int = 300) -> "CacheConfig":
        """`full`, `window:N`, `stac` or `stac:NAME=VALUE,...` (command-line form; NAME a `StacOptions` field)."""
        if text == "full":
            return cls.full(max_frames)
        if text == "stac":
            return cls.stac()
        if text.startswith("stac:"):
            try:
                return cls.stac(**dict(parse_stac_option(item) for item in text[5:].split(",") if item))
            except (ValueError, TypeError) as e:
                raise ValueError(f"bad cache spec {text!r}: {e}") from e
        if text.startswith("window:"):
            try:
                return cls.window(int(text.split(":", 1)[1]))
            except ValueError as e:
                raise ValueError(f"bad cache spec {text!r}: {e}") from e
        raise ValueError(f"unknown cache spec {text!r}; expected full, window:N, stac or stac:NAME=VALUE,...")


def parse_stac_option(text: str) -> tuple[str, object]:
    """`NAME=VALUE` for a `StacOptions` field -> (NAME, VALUE converted to the field's type; an enum's stays its
    string, which `CacheConfig.stac` converts). ValueError names the problem."""
    name, sep, value = text.partition("=")
    defaults = StacOptions()
    if not sep or name not in {f.name for f in dataclasses.fields(StacOptions)}:
        raise ValueError(f"expected NAME=VALUE with NAME a StacOptions field, got {text!r}")
    default = getattr(defaults, name)
    if isinstance(default, bool):
        if value.lower() not in ("true", "false", "1", "0"):
            raise ValueError(f"bad value for {name}: {value!r} (expected true or false)")
        return name, value.lower() in ("true", "1")
    if isinstance(default, enum.Enum):
        return name, value
    try:
        return name, type(default)(value)
    except ValueError:
        raise ValueError(f"bad value for {name}: {value!r} (expected {type(default).__name__})") from None


def as_enum(enum_cls, value):
    """Accept an enum member or its string value; raise a clear error otherwise."""
    if isinstance(value, enum_cls):
        return value
    try:
        return enum_cls(value)
    except ValueError:
        choices = [m.value for m in enum_cls]
        raise ValueError(f"unknown {enum_cls.__name__} {value!r}; expected one of {choices}") from None

