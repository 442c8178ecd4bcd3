import sys

from stac_jax.train.cli import main

sys.exit(main())
