"""``python -m fper_jax key=value ...`` is ``python -m fper_jax.train key=value ...``."""

import sys

from fper_jax.train import main

sys.exit(main())
