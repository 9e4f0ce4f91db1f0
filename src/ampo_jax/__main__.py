"""``python -m ampo_jax`` is the ``ampo`` command."""

import sys

from ampo_jax.cli import main

sys.exit(main())
