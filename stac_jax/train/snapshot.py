"""`python -m stac_jax.train.snapshot RUN DEST`: export a running (or stopped) training run's newest checkpoint.

    python -m stac_jax.train.snapshot runs/small ckpt/step-latest
    stac-jax reconstruct frames/ --checkpoint ckpt/step-latest

Reads RUN/train_config.json and RUN/state/<newest step>; writes DEST (a stac_jax checkpoint), which must not exist.
"""
from __future__ import annotations

import argparse
import sys

from stac_jax.train.loop import export_latest


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m stac_jax.train.snapshot", description=__doc__.split("\n\n")[0])
    p.add_argument("run", help="training run directory (holds train_config.json and state/)")
    p.add_argument("dest", help="where to write the stac_jax checkpoint (must not exist)")
    args = p.parse_args(argv)
    try:
        dest, step = export_latest(args.run, args.dest)
    except (ValueError, FileExistsError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"wrote {dest} (training step {step})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
