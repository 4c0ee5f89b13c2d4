"""``python -m offline_rl_bench`` is ``bench``."""

import sys

from offline_rl_bench.cli import main

sys.exit(main())
