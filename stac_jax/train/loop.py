"""The training run: init or resume, jitted steps, orbax training checkpoints, a JSON log, the final export.

    OUT/
      train_config.json   the run's TrainConfig (a resumed run must match it)
      state/<step>/       orbax CheckpointManager: params, optimiser state, step (last `keep` kept)
      log.json            {"config": ..., "entries": [{"step", "time_s", "lr", "objective", ...}]}
                          (time_s: wall seconds of the step, the next batch rendered meanwhile)
      final/              stac_jax checkpoint (stac_jax.load), written when the run reaches `steps`

The data of step i depends only on (data seed, i) and the step is deterministic on CPU, so a killed run resumed
from its last checkpoint reaches the same parameters as an uninterrupted one (tests/test_train.py).
Every file is written to a temporary name and renamed, so a killed run leaves no half-written output.
"""
from __future__ import annotations

import dataclasses
import enum
import json
import os
import shutil
import time
from pathlib import Path
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from stac_jax import checkpoint as ckpt
from stac_jax.attention import AttentionImpl
from stac_jax.model.stacking import stack_layers
from stac_jax.config import ModelConfig, ModelKind, as_enum
from stac_jax.model.vggt import CausalVGGT
from stac_jax.train.data import Batch, DataConfig, DataWalk, make_batch, to_device
from stac_jax.train.forward import METHODS, causal_forward
from stac_jax.train.losses import LossConfig, total_loss
from stac_jax.train.matching import contrast_loss, flow_loss, match_loss
from stac_jax.train.optim import OptimConfig, make_optimizer, schedule
from stac_jax.train.sizes import ModelSize, model_config

DTYPES = {"float32": jnp.float32, "bfloat16": jnp.bfloat16}
MAX_SKIPPED_IN_A_ROW = 10  # consecutive skipped (non-finite) updates after which a run counts as diverged


class PositionTable(enum.Enum):
    """How a fresh encoder position table is drawn."""

    NORMAL = "normal"  # normal(0, pos_embed_std), as DINOv2 (0.02)
    SINCOS = "sincos"  # fixed-frequency 2D sin-cos (MAE): half the channels by row, half by column, times
    # pos_embed_std / 0.7 (sin-cos values have std ~0.7); differences of positions are then smooth in the channels


class Trainable(enum.Enum):
    """Which params a run updates (the others stay as they started: an `init_from` checkpoint's)."""

    ALL = "all"
    CAMERA_HEAD = "camera-head"  # the camera head alone on a frozen trunk (docs/TRAINING.md, session 16): the
    # gradient flows through the head only, so a step costs little more than the forward
    DEPTH_HEAD = "depth-head"  # the depth head alone: a probe of what depth the frozen trunk's tokens hold
    DENSE_HEADS = "dense-heads"  # the depth and point heads on the frozen trunk

    @property
    def param_groups(self) -> tuple[str, ...] | None:
        """The top-level param groups this choice updates (None: every param)."""
        return {Trainable.ALL: None, Trainable.CAMERA_HEAD: ("camera_head",), Trainable.DEPTH_HEAD: ("depth_head",),
                Trainable.DENSE_HEADS: ("depth_head", "point_head")}[self]


def sincos_table(grid: int, channels: int) -> np.ndarray:
    """[1 + grid², C] 2D sin-cos position table (the first row, the class token's, 0)."""
    if channels % 4:
        raise ValueError(f"a sin-cos table needs channels divisible by 4, got {channels}")
    quarter = channels // 4
    freq = 1.0 / 10000.0 ** (np.arange(quarter) / quarter)  # [C/4]
    rows, cols = np.meshgrid(np.arange(grid), np.arange(grid), indexing="ij")
    parts = [f(np.outer(axis.reshape(-1), freq)) for axis in (rows, cols) for f in (np.sin, np.cos)]
    return np.concatenate([np.zeros((1, channels)), np.concatenate(parts, axis=1)], axis=0)


@dataclasses.dataclass(frozen=True)
class SecondLength:
    """A second sequence shape a run interleaves with its own: steps every−1, 2·every−1, ... train on `frames`-frame
    sequences in causal chunks of `chunk`, the depth and point heads on `head_frames` of them (0: all), their camera
    steps drawn up to `max_step_deg` (None: the run's). So one run fits the camera to short and long streams at once
    (docs/TRAINING.md, session 29); each shape compiles its step."""

    frames: int
    chunk: int = 1
    head_frames: int = 0
    every: int = 2
    max_step_deg: float | None = None

    def __post_init__(self):
        if self.every < 2:
            raise ValueError(f"the second length's every must be >= 2 (every step would be the second length: "
                             f"set frames instead), got {self.every}")

    def takes(self, step: int) -> bool:
        """Whether step `step` (0-based) trains on this length."""
        return step % self.every == self.every - 1


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    size: ModelSize = ModelSize.SMALL
    data: DataConfig = DataConfig()
    optim: OptimConfig = OptimConfig()
    loss: LossConfig = LossConfig()
    steps: int = 1000
    chunk: int = 1  # frames per causal chunk (1 = StreamVGGT / STream3R frame-causal training)
    dtype: str = "float32"  # compute dtype of the aggregator ("bfloat16" optional; params stay float32)
    remat: bool = False
    forward: str = "masked"  # the causal forward's method (train/forward.py): "masked" one pass, or "scan"
    init_seed: int = 0
    init_from: str | None = None  # a stac_jax checkpoint whose params start the run (fine-tuning); None: init_seed
    pos_embed_std: float = 0.02  # std of the fresh encoder position table (DINOv2's 0.02; larger: readable position)
    pos_embed_init: PositionTable = PositionTable.NORMAL  # how it is drawn
    layer_scale_init: float = 0.01  # the fresh LayerScale gammas (VGGT's and DINOv2's 0.01; 1: full residual branches)
    qk_norm_init: float = 1.0  # the fresh q/k-norm scales: attention logits are bounded by qk_norm_init² · √D
    trainable: Trainable = Trainable.ALL  # which params the run updates
    second: SecondLength | None = None  # a second sequence shape interleaved with `data`'s (None: one shape)
    checkpoint_every: int = 50
    keep: int = 2

    def __post_init__(self):
        object.__setattr__(self, "size", as_enum(ModelSize, self.size))
        object.__setattr__(self, "pos_embed_init", as_enum(PositionTable, self.pos_embed_init))
        object.__setattr__(self, "trainable", as_enum(Trainable, self.trainable))
        if isinstance(self.second, dict):
            object.__setattr__(self, "second", SecondLength(**self.second))
        if self.dtype not in DTYPES:
            raise ValueError(f"dtype must be one of {sorted(DTYPES)}, got {self.dtype!r}")
        if not 0.0 < self.pos_embed_std < float("inf"):
            raise ValueError(f"pos_embed_std must be a positive finite number, got {self.pos_embed_std}")
        for name in ("layer_scale_init", "qk_norm_init"):
            if not 0.0 < getattr(self, name) < float("inf"):
                raise ValueError(f"{name} must be a positive finite number, got {getattr(self, name)}")
        if self.steps < 1 or self.checkpoint_every < 1 or self.keep < 1:
            raise ValueError("steps, checkpoint_every and keep must be >= 1")
        if self.forward not in METHODS:
            raise ValueError(f"forward must be one of {METHODS}, got {self.forward!r}")
        if self.remat and self.forward != "scan":
            raise ValueError("remat applies to the scan forward only (forward='scan')")
        if self.data.head_frames not in (0, self.data.frames) and self.forward != "masked":
            raise ValueError("head_frames applies to the masked forward only (forward='masked')")
        if self.loss.uses_matches:
            model = self.model
            if not self.data.matches or self.forward != "masked":
                raise ValueError("the match, flow and contrast losses need data.matches=True and the masked forward")
            if not (0 <= self.loss.match_layer < model.depth and 0 <= self.loss.match_head < model.num_heads):
                raise ValueError(f"match_layer must be in [0, {model.depth}) and match_head in "
                                 f"[0, {model.num_heads}), got {self.loss.match_layer}, {self.loss.match_head}")
            if not 0 <= self.loss.flow_at < model.depth:
                raise ValueError(f"flow_layer must be in [0, {model.depth}) or -1, got {self.loss.flow_layer}")
        if self.chunk < 1 or self.data.frames % self.chunk:
            raise ValueError(f"frames ({self.data.frames}) must be a positive multiple of chunk ({self.chunk})")
        if self.second is not None:
            try:
                self.phase(self.second.every - 1)  # the second shape's own checks
            except ValueError as e:
                raise ValueError(f"second length: {e}") from None

    def phase(self, step: int) -> "TrainConfig":
        """The one-shape config that trains step `step` (0-based): this run's shape, or its second one."""
        if self.second is None:
            return self
        if not self.second.takes(step):
            return dataclasses.replace(self, second=None)
        data = dataclasses.replace(self.data, frames=self.second.frames, head_frames=self.second.head_frames,
                                   max_step_deg=(self.data.max_step_deg if self.second.max_step_deg is None
                                                 else self.second.max_step_deg))
        return dataclasses.replace(self, data=data, chunk=self.second.chunk, second=None)

    @property
    def model(self) -> ModelConfig:
        return model_config(self.size, img_size=max(self.data.height, self.data.width))

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["size"] = self.size.value
        d["pos_embed_init"] = self.pos_embed_init.value
        d["trainable"] = self.trainable.value
        d["data"]["texture"] = self.data.texture.value
        d["data"]["walk"] = self.data.walk.value
        d["loss"]["rotation_loss"] = self.loss.rotation_loss.value
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "TrainConfig":
        """Inverse of `to_dict` (a run directory's train_config.json)."""
        data = {"walk": DataWalk.SHIFTED.value, **d["data"]}  # written before the walk was recorded: the old one
        return cls(**{**d, "data": DataConfig(**data), "optim": OptimConfig(**d["optim"]),
                      "loss": LossConfig(**d["loss"])})


_TOKEN_STD = {"pos_embed": 0.02, "cls_token": 1e-6, "register_tokens": 1e-6, "camera_token": 1e-6,
              "register_token": 1e-6, "mask_token": 0.0, "empty_pose_tokens": 0.0}


def init_params(cfg: ModelConfig, seed: int, pos_embed_std: float = _TOKEN_STD["pos_embed"],
                table: PositionTable = PositionTable.NORMAL, layer_scale: float = 0.01, qk_norm: float = 1.0):
    """Freshly initialised params (a Flax param tree), drawn in numpy from the tree's shapes.

    Flax's own `init` compiles the whole forward (~1 min on 2 CPU cores even for the micro model); the rules
    here are the modules' defaults: Dense/Conv kernels LeCun normal (std 1/sqrt(fan_in)), biases 0, LayerNorm
    scales 1 (the attention's q/k-norm scales `qk_norm`), LayerScale gammas `layer_scale` (0.01, VGGT's), learned
    tokens normal(std in `_TOKEN_STD`; the encoder's position table's `pos_embed_std`, DINOv2's 0.02 by default, or
    a sin-cos `table`). Deterministic in `seed`.
    """
    stds = {**_TOKEN_STD, "pos_embed": pos_embed_std}
    rng = np.random.default_rng([seed, 0x1417])

    def leaf(path, x):
        name = path[-1].key
        if name == "kernel":
            fan_in = int(np.prod(x.shape[:-1]))
            return rng.normal(0.0, 1.0 / np.sqrt(fan_in), x.shape).astype(np.float32)
        if name == "bias":
            return np.zeros(x.shape, np.float32)
        if name == "scale":
            qk = len(path) >= 2 and path[-2].key in ("q_norm", "k_norm")
            return np.full(x.shape, qk_norm if qk else 1.0, np.float32)
        if name == "gamma":
            return np.full(x.shape, layer_scale, np.float32)
        if name == "pos_embed" and table is PositionTable.SINCOS:
            grid = int(round(np.sqrt(x.shape[1] - 1)))
            return (sincos_table(grid, x.shape[2])[None] * (pos_embed_std / 0.7)).astype(np.float32)
        if name in stds:
            return (rng.normal(0.0, 1.0, x.shape) * stds[name]).astype(np.float32)
        raise ValueError(f"no initialisation rule for param {jax.tree_util.keystr(path)}")

    shapes = ckpt.param_shapes(cfg)  # the per-layer layout, so fan-ins are per layer and draws match it
    return jax.tree.map(jnp.asarray, stack_layers(jax.tree_util.tree_map_with_path(leaf, shapes)))


_STEP_CACHE: dict = {}  # compiled train steps shared by runs of the same configuration (tests, resumed pieces)


def train_step_for(cfg: TrainConfig):
    """(optimizer, jitted step) for a config; runs differing only in bookkeeping share one compiled step."""
    key = dataclasses.replace(cfg, init_seed=0, init_from=None, checkpoint_every=1, keep=1)
    if key not in _STEP_CACHE:
        optimizer = make_optimizer(cfg.optim, cfg.steps)
        _STEP_CACHE[key] = (optimizer, make_train_step(cfg, optimizer))
    return _STEP_CACHE[key]


def fresh_state(cfg: TrainConfig):
    """(params, optimiser state) at step 0, committed to the default device like restored ones, so fresh and
    resumed runs share one compiled step (uncommitted arrays would compile it a second time)."""
    optimizer, _ = train_step_for(cfg.phase(0))  # one optimiser for every phase (the same optim and steps)
    params = (init_params(cfg.model, cfg.init_seed, cfg.pos_embed_std, cfg.pos_embed_init, cfg.layer_scale_init,
                          cfg.qk_norm_init) if cfg.init_from is None
              else _params_from(cfg))
    return jax.device_put((params, optimizer.init(params)), jax.devices()[0])


def _params_from(cfg: TrainConfig):
    """The params of the checkpoint `cfg.init_from`, which must hold this run's model configuration."""
    model = ckpt.load(cfg.init_from)
    if model.config != cfg.model:
        diff = sorted(k for k, v in dataclasses.asdict(cfg.model).items() if dataclasses.asdict(model.config)[k] != v)
        raise ValueError(f"--init-from {cfg.init_from}: its model differs from this run's in {diff}")
    return jax.tree.map(jnp.asarray, model.params)


def make_train_step(cfg: TrainConfig, optimizer):
    """jitted (params, opt_state, batch) -> (params, opt_state, metrics); params and state donated."""
    model = CausalVGGT(cfg.model, DTYPES[cfg.dtype], attention=AttentionImpl.XLA_DENSE)  # differentiable

    matching = cfg.loss.uses_matches

    def loss_fn(params, batch: Batch):
        out = causal_forward(model, params, batch.images, cfg.chunk, cfg.remat, cfg.forward, batch.head_frames,
                             return_layers=matching)
        match = None
        if matching:
            patch = cfg.model.patch_size
            layer, grid = cfg.loss.match_layer, (cfg.data.height // patch, cfg.data.width // patch)
            match = match_loss(params, cfg.model, layer, cfg.loss.match_head, out.layers[layer], out.agg_k[layer],
                               batch.matches, grid, cfg.loss.match_moved_only,
                               cfg.loss.match_radius)
            match = (*match, flow_loss(out.layers[cfg.loss.flow_at], batch.flow, batch.flow_valid, cfg.model),
                     *contrast_loss(out.layers[layer], batch.matches, cfg.model, cfg.loss.contrast_temperature))
        return total_loss(out, batch, cfg.loss, match)

    groups = cfg.trainable.param_groups

    def gradients(params, batch: Batch):
        if groups is None:
            return jax.value_and_grad(loss_fn, has_aux=True)(params, batch)
        # some heads alone: differentiate through them only; every other param gets a zero gradient
        head_loss = lambda heads: loss_fn({**params, **heads}, batch)  # noqa: E731
        value, head_grads = jax.value_and_grad(head_loss, has_aux=True)({name: params[name] for name in groups})
        return value, {**jax.tree.map(jnp.zeros_like, params), **head_grads}

    def frozen(updates):  # zero updates outside the trainable params (AdamW's weight decay included)
        if groups is None:
            return updates
        return {**jax.tree.map(jnp.zeros_like, updates), **{name: updates[name] for name in groups}}

    def step(params, opt_state, batch: Batch):
        (_, parts), grads = gradients(params, batch)
        grad_norm = _global_norm(grads)
        updates, new_opt_state = optimizer.update(grads, opt_state, params)
        updates = frozen(updates)
        new_params = jax.tree.map(lambda p, u: p + u, params, updates)
        # a non-finite gradient skips the update (params and optimiser state kept), as AMP's loss scaler does
        finite = jnp.isfinite(grad_norm)
        params, opt_state = jax.tree.map(lambda new, old: jnp.where(finite, new, old),
                                         (new_params, new_opt_state), (params, opt_state))
        return params, opt_state, {**parts, "grad_norm": grad_norm, "skipped": 1.0 - finite.astype(jnp.float32)}

    return jax.jit(step, donate_argnums=(0, 1))


def _global_norm(tree):
    return jnp.sqrt(sum(jnp.sum(jnp.square(x)) for x in jax.tree.leaves(tree)))


def _write_json(path: Path, obj) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=1)
    os.replace(tmp, path)


@dataclasses.dataclass
class TrainResult:
    params: object
    step: int  # steps done
    log: list
    final: Path | None  # the exported checkpoint, when the run reached cfg.steps


def _prepare_out(out: Path, cfg: TrainConfig, resume: bool) -> None:
    cfg_path = out / "train_config.json"
    if out.exists() and any(out.iterdir()):
        if not resume:
            raise FileExistsError(f"{out} is not empty; pass --resume to continue the run in it")
        if not cfg_path.is_file():
            raise ValueError(f"cannot resume in {out}: no train_config.json (not a training directory)")
        try:  # through TrainConfig, so a run written before an option existed reads as that option's default
            saved = TrainConfig.from_dict(json.loads(cfg_path.read_text()))
        except (TypeError, ValueError) as e:
            raise ValueError(f"cannot resume in {out}: its train_config.json is not a run config ({e})") from None
        if saved != cfg:
            old, new = saved.to_dict(), cfg.to_dict()
            diff = sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k))
            raise ValueError(f"cannot resume in {out}: the run's config differs in {diff}")
    out.mkdir(parents=True, exist_ok=True)
    if not cfg_path.is_file():
        _write_json(cfg_path, cfg.to_dict())


def _training_meta(cfg: TrainConfig, step: int) -> dict:
    """The export's "training" record: this run's steps and config, and with `init_from` the steps of every run
    before it (`total_steps`, what the model has been trained for)."""
    before = 0
    if cfg.init_from is not None:
        prior = ckpt.read_meta(cfg.init_from).get("training", {})
        before = int(prior.get("total_steps", prior.get("steps", 0)))
    return {"steps": step, "total_steps": before + step, "config": cfg.to_dict()}


def _export(out: Path, params, cfg: TrainConfig, step: int) -> Path:
    final, partial = out / "final", out / ".final.partial"
    if partial.exists():
        shutil.rmtree(partial)
    ckpt.save(partial, params, cfg.model, ModelKind.STREAM3R,
              extra={"training": _training_meta(cfg, step)})
    if final.exists():
        shutil.rmtree(final)  # only reached on our own run directory (resume checked its train_config.json)
    os.replace(partial, final)
    return final


def export_latest(run_dir, dest) -> tuple[Path, int]:
    """Export the newest training checkpoint of `run_dir` as a stac_jax checkpoint at `dest` (must not exist).

    For looking at a run while it trains; reads only. Returns (dest, step)."""
    import orbax.checkpoint as ocp

    run_dir, dest = Path(run_dir).absolute(), Path(dest).absolute()
    cfg_path = run_dir / "train_config.json"
    if not cfg_path.is_file():
        raise ValueError(f"{run_dir} is not a training directory (no train_config.json)")
    if dest.exists():
        raise FileExistsError(f"{dest} exists; choose a new path")
    cfg = TrainConfig.from_dict(json.loads(cfg_path.read_text()))
    partial = dest.parent / f".{dest.name}.partial"
    if partial.exists():
        shutil.rmtree(partial)
    params, opt_state = fresh_state(dataclasses.replace(cfg, init_from=None))  # shapes only: no need to load it
    target = jax.tree.map(ocp.utils.to_shape_dtype_struct, {"params": params, "opt_state": opt_state})
    for attempt in range(3):  # a running trainer deletes old steps: copy the newest one away, then read the copy
        steps = sorted(int(p.name) for p in (run_dir / "state").glob("[0-9]*") if p.is_dir())
        if not steps:
            raise ValueError(f"{run_dir / 'state'} holds no checkpoint yet")
        step, copy = steps[-1], partial / "state"
        try:
            shutil.copytree(run_dir / "state" / str(step), copy / str(step))
            with ocp.CheckpointManager(copy, options=ocp.CheckpointManagerOptions(read_only=True)) as manager:
                params = manager.restore(step, args=ocp.args.StandardRestore(target))["params"]
            break
        except (FileNotFoundError, ValueError):
            shutil.rmtree(partial, ignore_errors=True)
            if attempt == 2:
                raise
    shutil.rmtree(partial)
    ckpt.save(partial, params, cfg.model, ModelKind.STREAM3R,
              extra={"training": _training_meta(cfg, step)})
    os.replace(partial, dest)
    return dest, step


def train(cfg: TrainConfig, out, resume: bool = False, time_limit_s: float | None = None,
          log: Callable[[str], None] = print, log_every: int = 10) -> TrainResult:
    """Train (or resume) in `out`; stop at cfg.steps (then export `final/`) or after `time_limit_s`."""
    import orbax.checkpoint as ocp

    out = Path(out).absolute()
    _prepare_out(out, cfg, resume)
    lr_at = schedule(cfg.optim, cfg.steps)
    options = ocp.CheckpointManagerOptions(max_to_keep=cfg.keep, enable_async_checkpointing=False)
    with ocp.CheckpointManager(out / "state", options=options) as manager:
        start = 0
        latest = manager.latest_step() if resume else None
        # a resumed run takes only the shapes of its start (its init_from checkpoint is not read again)
        params, opt_state = fresh_state(cfg if latest is None else dataclasses.replace(cfg, init_from=None))
        if latest is not None:
            target = jax.tree.map(ocp.utils.to_shape_dtype_struct, {"params": params, "opt_state": opt_state})
            restored = manager.restore(latest, args=ocp.args.StandardRestore(target))
            params, opt_state, start = restored["params"], restored["opt_state"], latest
            log(f"resumed at step {start} from {out / 'state'}")
        log_path = out / "log.json"
        entries = json.loads(log_path.read_text())["entries"] if (resume and log_path.is_file()) else []
        entries = [e for e in entries if e["step"] <= start]
        t0 = time.perf_counter()
        step = start
        batch = to_device(make_batch(cfg.phase(step).data, step)) if step < cfg.steps else None
        while step < cfg.steps:
            t_step = time.perf_counter()
            step_fn = train_step_for(cfg.phase(step))[1]
            params, opt_state, metrics = step_fn(params, opt_state, batch)  # dispatched; runs in the background
            # the next batch is rendered while this step computes (the same batches as without the overlap)
            batch = to_device(make_batch(cfg.phase(step + 1).data, step + 1)) if step + 1 < cfg.steps else None
            metrics = {k: float(v) for k, v in metrics.items()}  # blocks until the step is done
            step += 1
            entries.append({"step": step, "time_s": time.perf_counter() - t_step, "lr": float(lr_at(step - 1)),
                            **metrics})
            if metrics["skipped"]:
                log(f"step {step}: non-finite gradient (loss {metrics['objective']:.4f}); update skipped")
            recent = entries[-MAX_SKIPPED_IN_A_ROW:]
            if len(recent) == MAX_SKIPPED_IN_A_ROW and all(e.get("skipped", 0.0) for e in recent):
                raise FloatingPointError(f"step {step}: the last {MAX_SKIPPED_IN_A_ROW} gradients were not finite "
                                         f"(loss {metrics['objective']}); the run diverged")
            stop = time_limit_s is not None and time.perf_counter() - t0 > time_limit_s
            if step % cfg.checkpoint_every == 0 or step == cfg.steps or stop:
                manager.save(step, args=ocp.args.StandardSave({"params": params, "opt_state": opt_state}))
                manager.wait_until_finished()
                _write_json(log_path, {"config": cfg.to_dict(), "entries": entries})
            if step % log_every == 0 or step == cfg.steps or step == start + 1:
                log(f"step {step}/{cfg.steps} loss {metrics['objective']:.4f} ({entries[-1]['time_s']:.2f} s)")
            if stop:
                log(f"time limit reached after step {step}; resume with --resume")
                break
    _write_json(log_path, {"config": cfg.to_dict(), "entries": entries})
    final = _export(out, params, cfg, step) if step >= cfg.steps else None
    return TrainResult(params, step, entries, final)
