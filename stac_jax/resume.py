"""Save and restore a `Session` at a chunk boundary: the whole cache pytree (orbax) and the counters.

`save_session(session, path)` writes `path/state` (orbax, whatever leaves the policy's cache holds) and
`path/meta.json` (what the cache depends on: the model's fingerprint, the cache config, chunk size, dtype,
camera-cache mode, preprocessing mode, frame size, frames seen) into a temporary sibling folder renamed into
place, so a reader sees the old checkpoint or the new one, never a half-written one. `restore_session` refuses
a checkpoint whose meta differs, naming the field, and restores into the tree `policy.init` builds for the saved
frame size, so it stays generic when a policy's cache layout changes.
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil

import jax
import jax.numpy as jnp
import numpy as np


FORMAT = 2  # 2: the full and window caches' K, V head-major [L, B, H, C, D] (cache/frames.py)
_FINGERPRINTS: dict = {}  # id(params) -> fingerprint


class ResumeError(ValueError):
    """A session checkpoint that cannot be restored into this session."""


def model_fingerprint(model) -> str:
    """A digest of the model's config and every param's name, shape, dtype and sum (cached per model)."""
    key = id(model.params)
    if key not in _FINGERPRINTS:
        h = hashlib.sha256(json.dumps(model.config.to_dict(), sort_keys=True).encode())
        for path, leaf in jax.tree_util.tree_leaves_with_path(model.params):
            arr = np.asarray(leaf)
            h.update(f"{jax.tree_util.keystr(path)}{arr.shape}{arr.dtype}{float(arr.sum(dtype=np.float64)):.9e}"
                     .encode())
        _FINGERPRINTS[key] = (model.params, h.hexdigest()[:16])  # keep params alive: the id stays unique
    return _FINGERPRINTS[key][1]


def session_meta(session) -> dict:
    """What a restored cache must agree on, as JSON-able values."""
    return {
        "format": FORMAT,
        "model": model_fingerprint(session.model),
        "cache_config": repr(session.cache_config),
        "chunk_size": session.chunk_size,
        "dtype": jnp.dtype(session._engine.dtype).name,
        "camera_cache": session.camera_mode.value,
        "preprocess_mode": session.preprocess_mode,
        "frame_size": list(session._engine.hw) if session._engine.hw is not None else None,
    }


_NAMES = {"model": "another model", "cache_config": "another cache config", "chunk_size": "another chunk size",
          "dtype": "another dtype", "camera_cache": "another camera-cache mode",
          "preprocess_mode": "another preprocessing mode", "frame_size": "another frame size",
          "format": "another checkpoint format"}


def save_session(session, path) -> None:
    """Write the session's cache and counters to `path` atomically (only at a chunk boundary)."""
    import orbax.checkpoint as ocp

    if session._pending:
        raise ValueError(f"{len(session._pending)} frames are buffered in a partial chunk; save after push() "
                         "returned a chunk's results (or after flush())")
    path = os.path.abspath(os.fspath(path))
    tmp = f"{path}.tmp-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    os.makedirs(tmp)
    meta = dict(session_meta(session), frames_seen=int(session._next_index))
    if session._engine.cache is not None:
        ckptr = ocp.StandardCheckpointer()
        ckptr.save(os.path.join(tmp, "state"), session._engine.cache)
        ckptr.wait_until_finished()  # the next step donates these buffers
    with open(os.path.join(tmp, "meta.json"), "w") as f:
        json.dump(meta, f, indent=1)
    _replace_dir(tmp, path)


def _replace_dir(src: str, dst: str) -> None:
    """Rename `src` to `dst`, replacing an existing `dst` (moved aside first, then deleted)."""
    old = f"{dst}.old-{os.getpid()}"
    if os.path.exists(dst):
        os.rename(dst, old)
    os.rename(src, dst)
    shutil.rmtree(old, ignore_errors=True)


def read_meta(path) -> dict:
    meta_path = os.path.join(os.fspath(path), "meta.json")
    try:
        with open(meta_path) as f:
            return json.load(f)
    except FileNotFoundError:
        raise ResumeError(f"{os.fspath(path)} is not a session checkpoint (no meta.json)") from None
    except (OSError, json.JSONDecodeError) as e:
        raise ResumeError(f"cannot read {meta_path}: {e}") from None


def restore_session(session, path) -> None:
    """Load a checkpoint written by `save_session` into a fresh `session` built with the same arguments."""
    import orbax.checkpoint as ocp

    if session._pending or session._next_index:
        raise ValueError("restore() needs a fresh Session (no frames pushed yet)")
    meta = read_meta(path)
    mine = session_meta(session)
    for key in _NAMES:
        if key == "frame_size":
            continue
        if meta.get(key) != mine[key]:
            raise ResumeError(f"checkpoint {os.fspath(path)} is from {_NAMES[key]}: {key} {meta.get(key)!r}, "
                              f"this session has {mine[key]!r}")
    hw = meta.get("frame_size")
    engine = session._engine
    if engine.hw is not None and hw is not None and tuple(hw) != tuple(engine.hw):
        raise ResumeError(f"checkpoint {os.fspath(path)} is from another frame size: {tuple(hw)}, this session "
                          f"has {tuple(engine.hw)}")
    if hw is None:  # saved before the first chunk: nothing to load
        return
    engine.start(1, tuple(hw))  # a fresh cache of this session's layout: the restore target
    target = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), engine.cache)
    try:
        cache = ocp.StandardCheckpointer().restore(os.path.join(os.fspath(path), "state"), target)
    except (ValueError, KeyError, FileNotFoundError) as e:
        raise ResumeError(f"checkpoint {os.fspath(path)} does not match this session's cache layout: {e}") from None
    frames_seen = int(meta["frames_seen"])
    engine.cache = jax.tree.map(lambda x: jnp.asarray(np.asarray(x)), cache)  # placed like a fresh cache
    engine.seen = [frames_seen]
    session._next_index = int(meta["frames_seen"])


def check_frame_size(path, hw: tuple[int, int]) -> None:
    """Refuse a checkpoint written for another frame size (before any frame is pushed)."""
    saved = read_meta(path).get("frame_size")
    if saved is not None and tuple(saved) != tuple(hw):
        raise ResumeError(f"checkpoint {os.fspath(path)} is from another frame size: {tuple(saved)}, the input "
                          f"has {tuple(hw)}")
