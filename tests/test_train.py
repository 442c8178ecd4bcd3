"""Training (stac_jax.train): the causal training forward equals streaming, losses against a plain reference,
one step lowers the loss, a killed-and-resumed run equals an uninterrupted one, the export loads and streams.

Everything runs the `micro` size on 2-frame (or 4-frame) 28x28 sequences, so it compiles one train step, one
training forward and one streaming step.
"""
from __future__ import annotations

import dataclasses
import functools
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import stac_jax
from stac_jax.checkpoint import Model, read_meta
from stac_jax.eval.synthetic.training import Split
from stac_jax.model.camera_head import activate_pose
from stac_jax.model.vggt import CausalVGGT
from stac_jax.train import losses
from stac_jax.train.cli import build_parser, config_from_args, main as cli_main
from stac_jax.train.data import Batch, DataConfig, make_batch, to_device
from stac_jax.train.forward import causal_forward
from stac_jax.attention import AttentionImpl
from stac_jax.train.loop import (SecondLength, TrainConfig, Trainable, export_latest, fresh_state, init_params,
                                  train, train_step_for)
from stac_jax.train.snapshot import main as snapshot_main
from stac_jax.train.optim import OptimConfig
from stac_jax.train.sizes import ModelSize, model_config

H = W = 28
CFG = TrainConfig(size=ModelSize.MICRO, data=DataConfig(batch=1, frames=2, height=H, width=W),
                  optim=OptimConfig(lr=2e-3, warmup_steps=0), steps=4, chunk=1, checkpoint_every=2)
MICRO = model_config(ModelSize.MICRO, img_size=H)


@functools.lru_cache(maxsize=None)
def _forward(chunk: int, method: str = "masked"):
    model = CausalVGGT(MICRO, attention=AttentionImpl.XLA_DENSE)  # the training model (differentiable)
    return jax.jit(lambda params, images: causal_forward(model, params, images, chunk, method=method))


def _sensitive_params(seed=0):
    """Micro params with LayerScale gammas 1 (at 0.01 every block barely changes the residual stream)."""
    params = init_params(MICRO, seed)
    return jax.tree_util.tree_map_with_path(
        lambda p, x: jnp.ones_like(x) if p[-1].key == "gamma" else x, params)


def _stream(params, frames, chunk):
    session_model = Model(params, MICRO)
    results = list(stac_jax.stream(list(frames), session_model, stac_jax.CacheConfig.full(len(frames)), chunk))
    return {k: np.stack([getattr(r, k) for r in results])
            for k in ("depth", "depth_conf", "world_points", "world_points_conf", "pose_enc")}


@pytest.mark.parametrize("method", ["masked", "scan"])
def test_training_forward_equals_streaming_and_is_causal(method):
    frames = make_batch(DataConfig(batch=1, frames=4, height=H, width=W), 0, Split.HELD_OUT).images  # [1, 4, H, W, 3]
    params = _sensitive_params()
    fwd = _forward(2, method)
    out = fwd(params, jnp.asarray(frames))
    streamed = _stream(params, frames[0], chunk=2)
    for name, ref in streamed.items():
        np.testing.assert_allclose(np.asarray(getattr(out, name))[0], ref, rtol=2e-4, atol=2e-4, err_msg=name)
    # the per-iteration poses the loss reads: [It, B, S, 9], the last one activated is the model's output
    assert out.pose_iters.shape == (MICRO.cam_iterations,) + out.pose_enc.shape
    np.testing.assert_allclose(np.asarray(activate_pose(out.pose_iters[-1])), np.asarray(out.pose_enc), rtol=1e-6,
                               atol=1e-6)
    # causality: changing the last chunk leaves the first chunk's outputs unchanged (bit for bit in the scan;
    # the masked pass adds exact zeros of the masked keys), and changes its own
    changed = frames.copy()
    changed[:, 2:] = changed[:, 2:][..., ::-1]
    out2 = fwd(params, jnp.asarray(changed))
    np.testing.assert_allclose(np.asarray(out2.world_points)[:, :2], np.asarray(out.world_points)[:, :2],
                               rtol=0, atol=1e-6 if method == "masked" else 0)
    np.testing.assert_allclose(np.asarray(out2.pose_enc)[:, :2], np.asarray(out.pose_enc)[:, :2],
                               rtol=0, atol=1e-6 if method == "masked" else 0)
    assert np.abs(np.asarray(out2.world_points)[:, 2:] - np.asarray(out.world_points)[:, 2:]).max() > 1e-2
    # and frame 1 sees frame 0 (same chunk), so the test above would catch a missing cache
    changed0 = frames.copy()
    changed0[:, 0] = changed0[:, 0][..., ::-1]
    out3 = fwd(params, jnp.asarray(changed0))
    assert np.abs(np.asarray(out3.world_points)[:, 2:] - np.asarray(out.world_points)[:, 2:]).max() > 1e-3


def test_masked_forward_refuses_what_it_cannot_do():
    model = CausalVGGT(MICRO, attention=AttentionImpl.XLA)  # the streaming attention has no own-key mask
    images = jnp.zeros((1, 4, H, W, 3))
    with pytest.raises(ValueError, match="XLA_DENSE"):
        causal_forward(model, init_params(MICRO, 0), images, 2)
    dense = CausalVGGT(MICRO, attention=AttentionImpl.XLA_DENSE)
    with pytest.raises(ValueError, match="multiple"):
        causal_forward(dense, init_params(MICRO, 0), images, 3)
    with pytest.raises(ValueError, match="method"):
        causal_forward(dense, init_params(MICRO, 0), images, 2, method="loop")
    with pytest.raises(ValueError, match="remat"):
        TrainConfig(remat=True)


def _reference_regression(pred, gt, mask, conf, gamma=1.0, alpha=0.2, scales=4):
    """Plain loops: VGGT's confidence-weighted regression and multi-scale gradient terms."""
    n, h, w, c = pred.shape
    err = np.linalg.norm(pred - gt, axis=-1)
    conf_term = [gamma * err[i, y, x] * conf[i, y, x] - alpha * np.log(conf[i, y, x])
                 for i in range(n) for y in range(h) for x in range(w) if mask[i, y, x]]
    grad_total = 0.0
    for k in range(scales):
        st = 2 ** k
        p, g, m, cf = pred[:, ::st, ::st], gt[:, ::st, ::st], mask[:, ::st, ::st], conf[:, ::st, ::st]
        d = (p - g) * m[..., None]
        total, hh, ww = 0.0, p.shape[1], p.shape[2]
        for i in range(n):
            for y in range(hh):
                for x in range(ww):
                    for ch in range(c):
                        if x + 1 < ww:
                            gx = min(abs(d[i, y, x + 1, ch] - d[i, y, x, ch]), 100.0) * m[i, y, x + 1] * m[i, y, x]
                            total += gamma * gx * cf[i, y, x + 1] - alpha * np.log(cf[i, y, x + 1])
                        if y + 1 < hh:
                            gy = min(abs(d[i, y + 1, x, ch] - d[i, y, x, ch]), 100.0) * m[i, y + 1, x] * m[i, y, x]
                            total += gamma * gy * cf[i, y + 1, x] - alpha * np.log(cf[i, y + 1, x])
        grad_total += total / max(m.sum() * c, 1)
    return {"conf": np.mean(conf_term), "reg": err[mask].mean(), "grad": grad_total / scales}


def test_regression_loss_matches_plain_reference():
    rng = np.random.default_rng(0)
    pred, gt = rng.normal(size=(2, 9, 7, 3)), rng.normal(size=(2, 9, 7, 3))
    mask = rng.random((2, 9, 7)) > 0.3
    conf = 1.0 + rng.exponential(size=(2, 9, 7))
    loss = jax.jit(functools.partial(losses.regression_loss, cfg=losses.LossConfig()))
    got = loss(jnp.asarray(pred, jnp.float32), jnp.asarray(gt, jnp.float32), jnp.asarray(mask),
               jnp.asarray(conf, jnp.float32))
    want = _reference_regression(pred, gt, mask, conf)
    for k in want:
        np.testing.assert_allclose(float(got[k]), want[k], rtol=1e-5, err_msg=k)


def _reference_camera(iters, gt, decay=0.6, focal=0.5):
    """Plain loops: VGGT's per-iteration L1 pose loss, FoV on the raw value."""
    total = 0.0
    n_it = len(iters)
    for k, raw in enumerate(iters):
        t = np.abs(raw[..., :3] - gt[..., :3]).mean()
        r = np.abs(raw[..., 3:7] - gt[..., 3:7]).mean()
        f = np.abs(raw[..., 7:] - gt[..., 7:]).mean()
        total += decay ** (n_it - 1 - k) * (t + r + focal * f)
    return total


def test_camera_loss_matches_plain_reference_and_revives_a_dead_fov():
    rng = np.random.default_rng(3)
    iters = rng.normal(size=(4, 2, 5, 9))  # [It, B, S, 9], FoV outputs of either sign
    gt = rng.normal(size=(2, 5, 9))
    gt[..., 7:] = np.abs(gt[..., 7:]) + 0.5
    loss = jax.jit(functools.partial(losses.camera_loss, cfg=losses.LossConfig()))
    got = loss(jnp.asarray(iters, jnp.float32), jnp.asarray(gt, jnp.float32))
    np.testing.assert_allclose(float(got["camera"]), _reference_camera(iters, gt), rtol=1e-5)
    last = np.concatenate([iters[-1][..., :7], np.maximum(iters[-1][..., 7:], 0)], -1)  # what the model outputs
    np.testing.assert_allclose(float(got["FL"]), np.abs(last[..., 7:] - gt[..., 7:]).mean(), rtol=1e-5)
    # decay 0 and the activated FoV: the last iteration only, as the loss was before
    old = losses.LossConfig(iteration_decay=0.0, fov_on_raw=False)
    d = np.abs(last - gt)
    np.testing.assert_allclose(float(losses.camera_loss(jnp.asarray(iters, jnp.float32), jnp.asarray(gt), old)
                                     ["camera"]), d[..., :3].mean() + d[..., 3:7].mean() + 0.5 * d[..., 7:].mean(),
                               rtol=1e-5)
    # a FoV output below zero: through the ReLU no gradient reaches it; on the raw value it is pulled up
    dead = jnp.asarray(iters, jnp.float32).at[..., 7:].set(-0.3)
    for cfg, alive in ((old, False), (losses.LossConfig(), True)):
        grad = jax.grad(lambda x: losses.camera_loss(x, jnp.asarray(gt, jnp.float32), cfg)["camera"])(dead)
        assert (np.asarray(grad[-1, ..., 7:]) < 0).all() == alive  # descent raises the FoV
        assert np.any(np.asarray(grad[-1, ..., 7:]) != 0) == alive


def test_exact_zero_residual_has_a_finite_gradient():
    # the shipped run's skipped updates: a prediction equal to the ground truth at one pixel (depth: bit for bit)
    rng = np.random.default_rng(1)
    gt = jnp.asarray(rng.uniform(0.5, 2.0, (2, 6, 5, 1)), jnp.float32)
    # frame 0 exact everywhere but at one pixel, frame 1 off everywhere but at one pixel
    pred = gt.at[0, 2, 3, 0].add(0.3).at[1].add(0.1).at[1, 4, 1, 0].set(gt[1, 4, 1, 0])
    mask = jnp.ones((2, 6, 5), bool)
    conf = jnp.full((2, 6, 5), 1.5, jnp.float32)

    def objective(p):
        parts = losses.regression_loss(p, gt, mask, conf, losses.LossConfig())
        return parts["conf"] + parts["reg"] + parts["grad"]

    value, grad = jax.value_and_grad(objective)(pred)
    assert np.isfinite(float(value)) and np.isfinite(np.asarray(grad)).all()
    want = _reference_regression(np.asarray(pred, np.float64), np.asarray(gt, np.float64), np.asarray(mask),
                                 np.asarray(conf, np.float64))
    np.testing.assert_allclose(float(value), want["conf"] + want["reg"] + want["grad"], rtol=1e-5)
    # and away from the zero the gradient is the plain norm's
    plain = jax.grad(lambda p: jnp.sum(jnp.linalg.norm(p - gt, axis=-1) * 0.7))(pred)
    safe = jax.grad(lambda p: jnp.sum(losses.safe_norm(p - gt) * 0.7))(pred)
    keep = np.asarray(jnp.abs(pred - gt)[..., 0] > 0)
    np.testing.assert_allclose(np.asarray(safe)[keep], np.asarray(plain)[keep], rtol=1e-6)
    assert np.asarray(safe)[..., 0][~keep].tolist() == [0.0] * int((~keep).sum())


def test_train_step_lowers_loss_on_fixed_batch():
    _, step = train_step_for(CFG)
    params, state = fresh_state(CFG)
    batch = to_device(make_batch(CFG.data, 0))
    first = None
    for _ in range(4):
        params, state, metrics = step(params, state, batch)
        first = float(metrics["objective"]) if first is None else first
    params, state, metrics = step(params, state, batch)
    assert np.isfinite(float(metrics["objective"])) and float(metrics["grad_norm"]) > 0
    assert float(metrics["objective"]) < first - 0.05 * abs(first), (first, float(metrics["objective"]))
    assert step._cache_size() == 1  # one compiled train step (train() below reuses it)


def _train_alone(cfg, metric: str, steps: int = 5) -> tuple[list[float], set[str]]:
    """`steps` updates of `cfg` on one fixed batch -> (`metric` after each, the top-level param groups changed)."""
    _, step = train_step_for(cfg)
    params, state = fresh_state(cfg)
    start = jax.tree.map(np.asarray, params)
    batch = to_device(make_batch(cfg.data, 0))
    values = []
    for _ in range(steps):
        params, state, metrics = step(params, state, batch)
        values.append(float(metrics[metric]))
    changed = {name for name in start
               if not all(jax.tree.leaves(jax.tree.map(lambda a, b: bool(np.array_equal(a, np.asarray(b))),
                                                       start[name], params[name])))}
    return values, changed


def test_training_the_camera_head_alone_leaves_every_other_param_and_lowers_the_camera_loss():
    cfg = dataclasses.replace(CFG, trainable="camera-head")
    assert cfg.trainable is Trainable.CAMERA_HEAD
    assert TrainConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    assert TrainConfig.from_dict({k: v for k, v in CFG.to_dict().items() if k != "trainable"}).trainable \
        is Trainable.ALL  # a run directory from before the option reads as training everything
    camera, changed = _train_alone(cfg, "camera_camera")
    assert camera[-1] < camera[0] - 0.05 * camera[0], camera
    assert changed == {"camera_head"}, changed
    args = build_parser().parse_args(["--out", "x", "--steps", "3", "--train-only", "camera-head",
                                      "--init-from", "ckpt"])
    assert config_from_args(args).trainable is Trainable.CAMERA_HEAD
    with pytest.raises(ValueError, match="--train-only camera-head .* needs --init-from"):
        config_from_args(build_parser().parse_args(["--out", "x", "--steps", "3", "--train-only", "camera-head"]))


@pytest.mark.parametrize("trainable, groups", [("depth-head", {"depth_head"}),
                                               ("dense-heads", {"depth_head", "point_head"})])
def test_training_the_dense_heads_alone_leaves_every_other_param_and_lowers_their_loss(trainable, groups):
    cfg = dataclasses.replace(CFG, trainable=trainable)
    assert set(cfg.trainable.param_groups) == groups
    depth, changed = _train_alone(cfg, "depth_reg")
    assert depth[-1] < depth[0] - 0.02 * depth[0], depth
    assert changed == groups, changed
    args = build_parser().parse_args(["--out", "x", "--steps", "3", "--train-only", trainable, "--init-from", "ckpt"])
    assert config_from_args(args).trainable.param_groups == cfg.trainable.param_groups


def _nan_depth_batch(index):
    b = make_batch(CFG.data, index)
    return b._replace(depth=np.full_like(b.depth, np.nan))


def test_non_finite_gradient_skips_the_update():
    _, step = train_step_for(CFG)
    params, state = fresh_state(CFG)
    before = [np.asarray(x) for x in jax.tree.leaves((params, state))]
    params, state, metrics = step(params, state, to_device(_nan_depth_batch(0)))
    assert float(metrics["skipped"]) == 1.0 and not np.isfinite(float(metrics["grad_norm"]))
    after = [np.asarray(x) for x in jax.tree.leaves((params, state))]
    for x, y in zip(before, after):
        np.testing.assert_array_equal(x, y)  # params and optimiser state untouched
    params, state, metrics = step(params, state, to_device(make_batch(CFG.data, 0)))
    assert float(metrics["skipped"]) == 0.0 and np.isfinite(float(metrics["max_conf"]))
    assert any(not np.array_equal(x, np.asarray(y)) for x, y in zip(before, jax.tree.leaves(params)))
    assert step._cache_size() == 1


def test_the_overlapped_loop_feeds_step_i_the_batch_of_step_i(tmp_path, monkeypatch):
    import stac_jax.train.loop as loop

    rendered, fed = [], []
    monkeypatch.setattr(loop, "make_batch", lambda data, index: rendered.append(index) or make_batch(data, index))
    optimizer, step = train_step_for(CFG)
    monkeypatch.setattr(loop, "train_step_for", lambda cfg: (optimizer, lambda p, o, b: (
        fed.append(int(np.asarray(b.images).sum() * 1e3)) or step(p, o, b))))
    train(CFG, tmp_path / "run", log=lambda _: None)
    assert rendered == list(range(CFG.steps))  # each batch rendered once, in order, none past the last step
    assert fed == [int(np.asarray(make_batch(CFG.data, i).images).sum() * 1e3) for i in range(CFG.steps)]


def test_a_run_that_keeps_skipping_is_stopped_as_diverged(tmp_path, monkeypatch):
    import stac_jax.train.loop as loop

    monkeypatch.setattr(loop, "make_batch", lambda data, index: _nan_depth_batch(index))
    cfg = TrainConfig(**{**CFG.__dict__, "steps": loop.MAX_SKIPPED_IN_A_ROW + 2})
    messages = []
    with pytest.raises(FloatingPointError, match="diverged"):
        train(cfg, tmp_path / "run", log=messages.append, log_every=100)
    assert sum("update skipped" in m for m in messages) == loop.MAX_SKIPPED_IN_A_ROW
    assert not (tmp_path / "run" / "final").exists()


class _Killed(Exception):
    pass


def _kill_at(step):
    def log(msg):
        if msg.startswith(f"step {step}/"):
            raise _Killed(msg)
    return log


def test_killed_run_resumes_to_the_uninterrupted_result(tmp_path):
    # the uninterrupted run through the command line (same config as CFG)
    rc = cli_main(["--out", str(tmp_path / "whole"), "--steps", "4", "--model-size", "micro", "--frames", "2",
                   "--height", str(H), "--width", str(W), "--lr", "2e-3", "--warmup", "0", "--checkpoint-every", "2"])
    assert rc == 0
    whole_log = json.loads((tmp_path / "whole" / "log.json").read_text())["entries"]
    with pytest.raises(_Killed):  # killed after step 3; its last checkpoint is step 2
        train(CFG, tmp_path / "piece", log=_kill_at(3), log_every=1)
    assert not (tmp_path / "piece" / "final").exists()
    with pytest.raises(FileExistsError, match="--resume"):
        train(CFG, tmp_path / "piece")
    with pytest.raises(ValueError, match="steps"):
        train(TrainConfig(**{**CFG.__dict__, "steps": 5}), tmp_path / "piece", resume=True)
    messages = []
    resumed = train(CFG, tmp_path / "piece", resume=True, log=messages.append, log_every=1)
    assert train_step_for(CFG)[1]._cache_size() == 1  # fresh, killed and resumed runs share one compiled step
    assert messages[0].startswith("resumed at step 2")
    a, b = stac_jax.load(tmp_path / "whole" / "final"), stac_jax.load(resumed.final)
    for x, y in zip(jax.tree.leaves(a.params), jax.tree.leaves(b.params)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    # a snapshot of the newest training state equals the run's export; it refuses to overwrite or a non-run
    assert snapshot_main([str(tmp_path / "whole"), str(tmp_path / "snap")]) == 0
    snap = stac_jax.load(tmp_path / "snap")
    for x, y in zip(jax.tree.leaves(a.params), jax.tree.leaves(snap.params)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    with pytest.raises(FileExistsError, match="exists"):
        export_latest(tmp_path / "whole", tmp_path / "snap")
    with pytest.raises(ValueError, match="not a training directory"):
        export_latest(tmp_path / "snap", tmp_path / "snap2")
    assert not (tmp_path / "snap2").exists()
    log = json.loads((tmp_path / "piece" / "log.json").read_text())["entries"]
    assert [e["step"] for e in log] == [1, 2, 3, 4]
    assert [e["objective"] for e in log] == [e["objective"] for e in whole_log]
    # the trained export streams (and equals the training forward on a held-out sequence)
    frames = make_batch(DataConfig(batch=1, frames=4, height=H, width=W), 0, Split.HELD_OUT).images
    streamed = _stream(b.params, frames[0], chunk=2)
    out = _forward(2)(b.params, jnp.asarray(frames))
    assert all(np.isfinite(v).all() for v in streamed.values())
    np.testing.assert_allclose(np.asarray(out.depth)[0], streamed["depth"], rtol=2e-4, atol=2e-4)


def test_a_second_length_is_interleaved_and_a_killed_mixed_run_resumes_to_the_uninterrupted_result(tmp_path,
                                                                                                     monkeypatch):
    import stac_jax.train.loop as loop

    cfg = dataclasses.replace(CFG, second=SecondLength(frames=4, chunk=2))
    args = ["--out", str(tmp_path / "whole"), "--steps", "4", "--model-size", "micro", "--frames", "2",
            "--height", str(H), "--width", str(W), "--lr", "2e-3", "--warmup", "0", "--checkpoint-every", "2",
            "--second-frames", "4", "--second-chunk", "2"]
    assert config_from_args(build_parser().parse_args(args)) == cfg
    assert TrainConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    assert (cfg.phase(0), cfg.phase(2)) == (CFG, CFG)  # the first shape's steps share a plain run's compiled step
    assert (cfg.phase(1).data.frames, cfg.phase(3).chunk, cfg.phase(1).second) == (4, 2, None)
    rendered = []
    monkeypatch.setattr(loop, "make_batch", lambda data, index: rendered.append((index, data.frames))
                        or make_batch(data, index))
    assert cli_main(args) == 0
    assert rendered == [(0, 2), (1, 4), (2, 2), (3, 4)]  # steps 1 and 3 (0-based) take the second length
    whole = json.loads((tmp_path / "whole" / "log.json").read_text())["entries"]
    with pytest.raises(_Killed):  # killed after step 3 (a second-length step); its last checkpoint is step 2
        train(cfg, tmp_path / "piece", log=_kill_at(3), log_every=1)
    with pytest.raises(ValueError, match="differs in"):
        train(CFG, tmp_path / "piece", resume=True)  # the same run without its second length is another run
    resumed = train(cfg, tmp_path / "piece", resume=True, log=lambda _: None)
    assert [e["objective"] for e in resumed.log] == [e["objective"] for e in whole]
    a = stac_jax.load(tmp_path / "whole" / "final")
    for x, y in zip(jax.tree.leaves(a.params), jax.tree.leaves(resumed.params)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    # the loop's second-length steps are the phase config's step (its frames and chunk) on that step's batch
    optimizer, plain_step = train_step_for(CFG)
    params, state = fresh_state(cfg)
    params, state, first = plain_step(params, state, to_device(make_batch(CFG.data, 0)))
    _, _, second = train_step_for(cfg.phase(1))[1](params, state, to_device(make_batch(cfg.phase(1).data, 1)))
    assert [float(first["objective"]), float(second["objective"])] == [e["objective"] for e in whole[:2]]
    assert train_step_for(cfg.phase(1))[1]._cache_size() == 1  # one compile per shape, resumed run included
    assert read_meta(resumed.final)["training"]["config"]["second"] == dataclasses.asdict(cfg.second)
    old = cfg.to_dict()
    del old["second"]  # a run directory written before the option: one length
    assert TrainConfig.from_dict(old) == CFG
    for bad, message in ((["--second-frames", "3", "--second-chunk", "2"], "second length: frames"),
                         (["--second-frames", "4", "--second-every", "1"], "every must be >= 2"),
                         (["--second-chunk", "4", "--second-every", "3"],
                          "--second-chunk, --second-every set .* needs --second-frames"),
                         (["--second-every", "2"], "--second-every set .* needs --second-frames")):
        with pytest.raises(ValueError, match=message):
            config_from_args(build_parser().parse_args(["--out", "x", "--steps", "1"] + bad))


def test_the_second_length_draws_its_own_camera_steps():
    cfg = config_from_args(build_parser().parse_args(
        ["--out", "x", "--steps", "2", "--frames", "2", "--max-step-deg", "40", "--second-frames", "4",
         "--second-max-step-deg", "6"]))
    assert cfg.second == SecondLength(frames=4, max_step_deg=6.0)
    assert (cfg.phase(0).data.max_step_deg, cfg.phase(1).data.max_step_deg) == (40.0, 6.0)
    assert dataclasses.replace(cfg, second=SecondLength(frames=4)).phase(1).data.max_step_deg == 40.0  # unset: the run's

    def turn_deg(data):  # the largest rotation between consecutive frames of the first rendered sequence
        quat = make_batch(dataclasses.replace(data, height=H, width=W, matches=False), 1).pose_enc[0, :, 3:7]
        return max(np.degrees(2 * np.arccos(min(1.0, abs(float(np.dot(a, b)))))) for a, b in zip(quat, quat[1:]))

    assert turn_deg(cfg.phase(1).data) < 6.0 + 1.0 < turn_deg(dataclasses.replace(cfg.phase(1).data, max_step_deg=40.0))
    for bad, message in ((["--second-frames", "4", "--second-max-step-deg", "70"], "second length: max_step_deg"),
                         (["--second-max-step-deg", "10"], "--second-max-step-deg set .* needs --second-frames")):
        with pytest.raises(ValueError, match=message):
            config_from_args(build_parser().parse_args(["--out", "x", "--steps", "1"] + bad))


def test_init_from_starts_at_the_checkpoints_params_and_refuses_another_model(tmp_path):
    first = train(CFG, tmp_path / "first", log=lambda m: None)
    tuned_cfg = TrainConfig(**{**CFG.__dict__, "steps": 1, "init_from": str(first.final),
                               "data": DataConfig(**{**CFG.data.__dict__, "seed": 3})})
    params, _ = fresh_state(tuned_cfg)
    for x, y in zip(jax.tree.leaves(params), jax.tree.leaves(stac_jax.load(first.final).params)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    tuned = train(tuned_cfg, tmp_path / "tuned", log=lambda m: None)
    assert read_meta(tuned.final)["training"]["total_steps"] == CFG.steps + 1  # the model's steps, both runs
    fresh = train(TrainConfig(**{**tuned_cfg.__dict__, "init_from": None}), tmp_path / "fresh", log=lambda m: None)
    assert tuned.log[0]["objective"] < fresh.log[0]["objective"]  # the trained start is better than a fresh one
    assert train_step_for(tuned_cfg)[1]._cache_size() == 1  # one compiled step for both starts
    other = TrainConfig(**{**tuned_cfg.__dict__, "data": DataConfig(**{**CFG.data.__dict__, "height": 42,
                                                                         "width": 42})})
    with pytest.raises(ValueError, match="differs"):
        fresh_state(other)


def test_command_line_loss_weights_reach_the_config(tmp_path, capsys):
    base = ["--out", str(tmp_path / "run"), "--steps", "3"]
    assert config_from_args(build_parser().parse_args(base)).loss == losses.LossConfig()
    cfg = config_from_args(build_parser().parse_args(base + ["--camera-weight", "0.25", "--focal-weight", "0.1"]))
    assert (cfg.loss.camera_weight, cfg.loss.focal_weight) == (0.25, 0.1)
    assert dataclasses.replace(cfg.loss, camera_weight=5.0, focal_weight=0.5) == losses.LossConfig()
    assert cli_main(base + ["--camera-weight", "-1"]) == 2
    assert "camera_weight must be a finite number >= 0" in capsys.readouterr().err
    cfg = config_from_args(build_parser().parse_args(base + ["--depth-weight", "4", "--point-weight", "0.5"]))
    assert (cfg.loss.depth_weight, cfg.loss.point_weight) == (4.0, 0.5)
    assert dataclasses.replace(cfg.loss, depth_weight=1.0, point_weight=1.0) == losses.LossConfig()
    assert cli_main(base + ["--depth-weight", "-1"]) == 2
    assert "depth_weight must be a finite number >= 0" in capsys.readouterr().err
    assert cli_main(base + ["--point-weight", "nan"]) == 2
    assert "point_weight must be a finite number >= 0" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()  # a refused configuration writes nothing
    cfg = config_from_args(build_parser().parse_args(base + ["--match-weight", "0.5", "--match-layer", "3",
                                                             "--match-head", "2"]))
    assert (cfg.loss.match_weight, cfg.loss.match_layer, cfg.loss.match_head, cfg.data.matches) == (0.5, 3, 2, True)
    assert not cfg.loss.match_moved_only
    cfg = config_from_args(build_parser().parse_args(base + ["--match-weight", "1", "--match-moved-only",
                                                             "--match-radius", "2"]))
    assert (cfg.loss.match_moved_only, cfg.loss.match_radius) == (True, 2)
    assert cli_main(base + ["--match-weight", "1", "--match-radius", "-1"]) == 2
    assert "match_radius must be >= 0, got -1" in capsys.readouterr().err
    assert config_from_args(build_parser().parse_args(base + ["--pos-embed-std", "0.7"])).pos_embed_std == 0.7
    assert config_from_args(build_parser().parse_args(base + ["--pos-embed-init", "sincos"])).pos_embed_init.value \
        == "sincos"
    assert cli_main(base + ["--match-weight", "1", "--match-layer", "9"]) == 2
    assert "match_layer must be in [0, 6)" in capsys.readouterr().err
    cfg = config_from_args(build_parser().parse_args(base + ["--flow-weight", "1", "--flow-layer", "2"]))
    assert (cfg.loss.flow_weight, cfg.loss.flow_at, cfg.data.matches) == (1.0, 2, True)
    assert config_from_args(build_parser().parse_args(base + ["--contrast-weight", "1"])).data.matches
    assert cli_main(base + ["--flow-weight", "1", "--flow-layer", "6"]) == 2
    assert "flow_layer must be in [0, 6) or -1, got 6" in capsys.readouterr().err



def test_depth_and_point_weights_scale_their_terms_of_the_objective():
    batch = make_batch(DataConfig(batch=1, frames=2, height=H, width=W), 0)
    model = CausalVGGT(MICRO, attention=AttentionImpl.XLA_DENSE)
    out = causal_forward(model, _sensitive_params(), jnp.asarray(batch.images), 1)
    objective, parts = losses.total_loss(out, to_device(batch), losses.LossConfig())
    depth = sum(float(parts[f"depth_{k}"]) for k in ("conf", "reg", "grad"))
    points = sum(float(parts[f"point_{k}"]) for k in ("conf", "reg", "grad"))
    assert abs(depth) > 1e-3 and abs(points) > 1e-3
    weighted, _ = losses.total_loss(out, to_device(batch), losses.LossConfig(depth_weight=4.0, point_weight=0.5))
    np.testing.assert_allclose(float(weighted), float(objective) + 3.0 * depth - 0.5 * points, rtol=1e-5, atol=1e-5)


def test_heads_on_a_subset_of_frames_equal_the_full_forward_there():
    data = DataConfig(batch=1, frames=4, height=H, width=W, head_frames=2)
    picks = [make_batch(data, step).head_frames for step in range(6)]
    for idx in picks:
        assert idx.dtype == np.int32 and idx.shape == (2,) and np.all(np.diff(idx) > 0) and idx.max() < 4
    assert np.array_equal(picks[3], make_batch(data, 3).head_frames)  # a pure function of the step (resumes)
    assert len({tuple(i) for i in picks}) > 1  # new frames at other steps
    assert make_batch(dataclasses.replace(data, head_frames=0), 0).head_frames is None
    assert make_batch(dataclasses.replace(data, head_frames=4), 0).head_frames is None
    with pytest.raises(ValueError, match="head_frames"):
        DataConfig(frames=4, head_frames=5)
    step = next(i for i, idx in enumerate(picks) if not np.array_equal(idx, [0, 1]))  # not the first K frames
    batch = make_batch(data, step)
    idx = batch.head_frames
    params = _sensitive_params()
    model = CausalVGGT(MICRO, attention=AttentionImpl.XLA_DENSE)
    full = causal_forward(model, params, jnp.asarray(batch.images), 1)
    part = causal_forward(model, params, jnp.asarray(batch.images), 1, head_frames=jnp.asarray(idx))
    assert part.depth.shape == (1, 2, H, W) and part.world_points.shape == (1, 2, H, W, 3)
    for name in ("depth", "depth_conf", "world_points", "world_points_conf"):
        np.testing.assert_allclose(np.asarray(getattr(part, name)), np.asarray(getattr(full, name))[:, idx],
                                   rtol=1e-6, atol=1e-6, err_msg=name)
    np.testing.assert_array_equal(np.asarray(part.pose_iters), np.asarray(full.pose_iters))
    # the loss of the subset equals the full loss of a batch holding only those frames' maps (camera: all frames)
    _, got = losses.total_loss(part, to_device(batch), losses.LossConfig())
    only = batch._replace(depth=batch.depth[:, idx], world_points=batch.world_points[:, idx],
                          valid=batch.valid[:, idx], head_frames=None)
    ref_out = full._replace(depth=full.depth[:, idx], depth_conf=full.depth_conf[:, idx],
                            world_points=full.world_points[:, idx], world_points_conf=full.world_points_conf[:, idx])
    _, want = losses.total_loss(ref_out, to_device(only), losses.LossConfig())
    for key in want:
        np.testing.assert_allclose(float(got[key]), float(want[key]), rtol=1e-5, err_msg=key)
    _, every = losses.total_loss(full, to_device(batch._replace(head_frames=None)), losses.LossConfig())
    assert float(every["depth_reg"]) != float(got["depth_reg"])  # the subset is not the whole sequence
    with pytest.raises(ValueError, match="masked forward only"):
        causal_forward(model, params, jnp.asarray(batch.images), 1, method="scan", head_frames=jnp.asarray(idx))
    cfg = config_from_args(build_parser().parse_args(["--out", "x", "--steps", "1", "--head-frames", "3"]))
    assert cfg.data.head_frames == 3
    with pytest.raises(ValueError, match="masked forward only"):  # refused when configured, not at the first step
        config_from_args(build_parser().parse_args(["--out", "x", "--steps", "1", "--head-frames", "3",
                                                    "--forward", "scan"]))


def test_pos_embed_std_scales_only_the_encoder_position_table():
    default, wide = init_params(MICRO, 0), init_params(MICRO, 0, pos_embed_std=1.0)
    table = lambda p: np.asarray(p["aggregator"]["patch_embed"]["pos_embed"])  # noqa: E731
    assert np.std(table(default)) == pytest.approx(0.02, rel=0.1)
    assert np.std(table(wide)) == pytest.approx(1.0, rel=0.1)
    np.testing.assert_allclose(table(wide), table(default) * 50.0, rtol=1e-5)  # the same draws, scaled
    flat = lambda p: jax.tree_util.tree_leaves_with_path(p)  # noqa: E731
    for (path, a), (_, b) in zip(flat(default), flat(wide)):
        if "pos_embed" not in jax.tree_util.keystr(path):
            np.testing.assert_array_equal(a, b)
    cfg = dataclasses.replace(CFG, pos_embed_std=1.0)
    np.testing.assert_array_equal(table(fresh_state(cfg)[0]), table(wide))
    with pytest.raises(ValueError, match="pos_embed_std must be a positive finite number, got 0.0"):
        dataclasses.replace(CFG, pos_embed_std=0.0)


def test_sincos_position_table_is_the_2d_sin_cos_of_row_and_column():
    from stac_jax.train.loop import PositionTable

    params = init_params(MICRO, 0, pos_embed_std=0.7, table=PositionTable.SINCOS)
    table = np.asarray(params["aggregator"]["patch_embed"]["pos_embed"])[0]  # [1 + g², C]
    g, c = int(round(np.sqrt(len(table) - 1))), table.shape[1]
    assert g >= 2
    quarter = c // 4
    np.testing.assert_array_equal(table[0], 0.0)  # the class token's row
    for r, col in ((0, 0), (0, g - 1), (g - 1, 0), (g - 1, g - 1)):
        row = table[1 + r * g + col]
        for k in range(quarter):
            f = 1.0 / 10000.0 ** (k / quarter)
            np.testing.assert_allclose(row[[k, quarter + k, 2 * quarter + k, 3 * quarter + k]],
                                       [np.sin(r * f), np.cos(r * f), np.sin(col * f), np.cos(col * f)], atol=1e-6)
    cfg = TrainConfig.from_dict({**dataclasses.replace(CFG, pos_embed_init="sincos").to_dict()})
    assert cfg.pos_embed_init is PositionTable.SINCOS
    with pytest.raises(ValueError, match="unknown PositionTable 'grid'"):
        dataclasses.replace(CFG, pos_embed_init="grid")


def test_layer_scale_init_sets_every_gamma_and_nothing_else():
    default, full = init_params(MICRO, 0), init_params(MICRO, 0, layer_scale=1.0)
    gammas = 0
    for (path, a), (_, b) in zip(jax.tree_util.tree_leaves_with_path(default),
                                 jax.tree_util.tree_leaves_with_path(full)):
        if jax.tree_util.keystr(path).endswith("['gamma']"):
            gammas += 1
            np.testing.assert_array_equal(a, np.float32(0.01))
            np.testing.assert_array_equal(b, 1.0)
        else:
            np.testing.assert_array_equal(a, b)
    assert gammas >= 6  # encoder, frame, global and camera-trunk blocks, two each
    cfg = TrainConfig.from_dict(dataclasses.replace(CFG, layer_scale_init=1.0).to_dict())
    assert cfg.layer_scale_init == 1.0
    gamma = lambda p: np.asarray(p["aggregator"]["layers"]["global_blocks"]["ls1"]["gamma"])  # noqa: E731
    np.testing.assert_array_equal(gamma(fresh_state(cfg)[0]), gamma(full))
    assert config_from_args(build_parser().parse_args(["--out", "x", "--steps", "1", "--layer-scale-init", "0.5"])) \
        .layer_scale_init == 0.5
    with pytest.raises(ValueError, match="layer_scale_init must be a positive finite number, got 0.0"):
        dataclasses.replace(CFG, layer_scale_init=0.0)


def test_qk_norm_init_sets_only_the_attention_q_and_k_norm_scales():
    default, sharp = init_params(MICRO, 0), init_params(MICRO, 0, qk_norm=2.0)
    changed = 0
    for (path, a), (_, b) in zip(jax.tree_util.tree_leaves_with_path(default),
                                 jax.tree_util.tree_leaves_with_path(sharp)):
        name = jax.tree_util.keystr(path)
        if name.endswith("['q_norm']['scale']") or name.endswith("['k_norm']['scale']"):
            changed += 1
            np.testing.assert_array_equal(a, 1.0)
            np.testing.assert_array_equal(b, 2.0)
        else:
            np.testing.assert_array_equal(a, b, err_msg=name)  # other LayerNorm scales stay 1
    assert changed >= 4  # q and k of the frame and global attentions at least
    cfg = TrainConfig.from_dict(dataclasses.replace(CFG, qk_norm_init=2.0).to_dict())
    q = lambda p: np.asarray(p["aggregator"]["layers"]["frame_blocks"]["attn"]["q_norm"]["scale"])  # noqa: E731
    np.testing.assert_array_equal(q(fresh_state(cfg)[0]), q(sharp))
    assert config_from_args(build_parser().parse_args(["--out", "x", "--steps", "1", "--qk-norm-init", "3"])) \
        .qk_norm_init == 3.0
    with pytest.raises(ValueError, match="qk_norm_init must be a positive finite number, got -1.0"):
        dataclasses.replace(CFG, qk_norm_init=-1.0)


def test_texture_reaches_the_data_from_the_cli_and_round_trips_the_run_config():
    from stac_jax.eval.synthetic.scene import TexturePattern

    cfg = config_from_args(build_parser().parse_args(["--out", "x", "--steps", "1", "--texture", "noise"]))
    assert cfg.data.texture is TexturePattern.NOISE
    saved = json.loads(json.dumps(cfg.to_dict()))  # what train_config.json holds
    assert saved["data"]["texture"] == "noise" and TrainConfig.from_dict(saved) == cfg
    old = CFG.to_dict()
    del old["data"]["texture"]  # a run directory written before the option: the periodic texture
    assert TrainConfig.from_dict(old).data.texture is TexturePattern.PERIODIC
    assert config_from_args(build_parser().parse_args(["--out", "x", "--steps", "1"])).data.texture \
        is TexturePattern.PERIODIC
    with pytest.raises(SystemExit):
        build_parser().parse_args(["--out", "x", "--steps", "1", "--texture", "marble"])


def test_sign_invariant_rotation_loss_takes_the_nearer_of_q_and_minus_q():
    rng = np.random.default_rng(7)
    quat = rng.normal(size=(2, 5, 4))  # [B, S, 4] raw head outputs
    gt = rng.normal(size=(2, 5, 4))
    gt /= np.linalg.norm(gt, axis=-1, keepdims=True)
    gt *= np.sign(gt[..., 3:4])  # w >= 0, as data.py writes it
    signed = losses.RotationLoss.SIGNED
    invariant = losses.RotationLoss.SIGN_INVARIANT
    q, g = jnp.asarray(quat, jnp.float32), jnp.asarray(gt, jnp.float32)
    np.testing.assert_allclose(float(losses.rotation_loss(q, g, signed)), np.abs(quat - gt).mean(), rtol=1e-6)
    per_frame = np.minimum(np.abs(quat - gt).sum(-1), np.abs(quat + gt).sum(-1))  # plain reference
    np.testing.assert_allclose(float(losses.rotation_loss(q, g, invariant)), per_frame.mean() / 4, rtol=1e-6)
    # the same rotation written with the other sign: no loss for the invariant term, a large one for VGGT's
    assert float(losses.rotation_loss(-g, g, invariant)) == 0.0
    assert float(losses.rotation_loss(-g, g, signed)) > 0.3
    # a camera just either side of 180 degrees about z: targets (0,0,±1,ε) written as w >= 0 are far apart
    # for the signed term and near for the invariant one
    eps = 0.02
    before, after = np.array([0, 0, 1, eps]), np.array([0, 0, -1, eps])
    before, after = (jnp.asarray(x / np.linalg.norm(x), jnp.float32)[None, None] for x in (before, after))
    assert float(losses.rotation_loss(before, after, invariant)) < 0.02 < 0.4 < float(
        losses.rotation_loss(before, after, signed))
    # it reaches camera_loss: a prediction of -q costs only the translation and FoV terms there
    pose = jnp.asarray(rng.normal(size=(2, 5, 9)), jnp.float32).at[..., 7:].set(1.0)
    flipped = pose.at[..., 3:7].set(-pose[..., 3:7])
    cfg = losses.LossConfig(rotation_loss="sign_invariant")
    assert cfg.rotation_loss is invariant
    assert float(losses.camera_loss(flipped[None], pose, cfg)["R"]) == 0.0
    assert float(losses.camera_loss(flipped[None], pose, losses.LossConfig())["R"]) > 0.3
    grad = jax.grad(lambda x: losses.camera_loss(x, pose, cfg)["camera"])(flipped[None] * 1.1)
    assert np.isfinite(np.asarray(grad)).all() and np.any(np.asarray(grad[..., 3:7]) != 0)
    with pytest.raises(ValueError, match="RotationLoss"):
        losses.LossConfig(rotation_loss="euler")


def test_rotation_loss_reaches_the_config_from_the_cli_and_round_trips_the_run_config():
    base = ["--out", "x", "--steps", "1"]
    assert config_from_args(build_parser().parse_args(base)).loss.rotation_loss is losses.RotationLoss.SIGNED
    cfg = config_from_args(build_parser().parse_args(base + ["--rotation-loss", "sign_invariant"]))
    assert cfg.loss.rotation_loss is losses.RotationLoss.SIGN_INVARIANT
    saved = json.loads(json.dumps(cfg.to_dict()))  # what train_config.json holds
    assert saved["loss"]["rotation_loss"] == "sign_invariant" and TrainConfig.from_dict(saved) == cfg
    old = CFG.to_dict()
    del old["loss"]["rotation_loss"]  # a run directory written before the option: VGGT's signed term
    assert TrainConfig.from_dict(old).loss.rotation_loss is losses.RotationLoss.SIGNED
    with pytest.raises(SystemExit):
        build_parser().parse_args(base + ["--rotation-loss", "euler"])


def test_a_run_written_before_an_option_existed_resumes_as_its_default(tmp_path):
    from stac_jax.train.loop import _prepare_out

    out = tmp_path / "run"
    out.mkdir()
    old = CFG.to_dict()
    del old["loss"]["rotation_loss"]  # train_config.json of a run made before --rotation-loss
    (out / "train_config.json").write_text(json.dumps(old))
    _prepare_out(out, CFG, resume=True)  # reads as the signed default: the same run
    assert json.loads((out / "train_config.json").read_text()) == old  # and the run's file is left as it was
    changed = dataclasses.replace(CFG, loss=dataclasses.replace(CFG.loss, rotation_loss="sign_invariant"))
    with pytest.raises(ValueError, match=r"differs in \['loss'\]"):
        _prepare_out(out, changed, resume=True)
    (out / "train_config.json").write_text(json.dumps({**old, "no_such_option": 1}))
    with pytest.raises(ValueError, match="not a run config"):
        _prepare_out(out, CFG, resume=True)
