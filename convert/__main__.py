"""python -m convert SRC OUT [--model streamvggt|stream3r] [--config META_JSON] [--force]"""
from __future__ import annotations

import argparse
import json
import sys

from convert.mapping import ConversionError, convert_state_dict
from convert.torch_io import CheckpointReadError, read_state_dict


def convert_file(src, out, model="stream3r", config_path=None, force=False, log=print):
    from stac_jax import checkpoint
    from stac_jax.config import ModelConfig, ModelKind, as_enum

    kind = as_enum(ModelKind, model)
    cfg = ModelConfig.from_json(config_path) if config_path else ModelConfig.released()
    state = read_state_dict(src)
    params, ignored = convert_state_dict(state, checkpoint.param_shapes(cfg))
    if ignored:
        log(f"skipped {len(ignored)} track_head.* tensors (the track head is not part of stac-jax)")
    checkpoint.save(out, params, cfg, kind, extra={"source": str(src), "ignored_keys": len(ignored)},
                    overwrite=force)
    log(f"wrote {out}: {len(state) - len(ignored)} tensors, model={kind.value}, config={json.dumps(cfg.to_dict())}")
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m convert", description=__doc__)
    ap.add_argument("src", help="torch checkpoint: .pth/.pt (state dict) or .safetensors")
    ap.add_argument("out", help="output checkpoint directory (must not exist unless --force)")
    ap.add_argument("--model", default="stream3r", choices=["streamvggt", "stream3r"])
    ap.add_argument("--config", default=None, help="JSON with a `config` object of meta.json keys (default: released 1B)")
    ap.add_argument("--force", action="store_true", help="replace an existing stac-jax checkpoint at OUT")
    args = ap.parse_args(argv)
    try:
        convert_file(args.src, args.out, args.model, args.config, args.force)
    except (ConversionError, CheckpointReadError, FileExistsError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
