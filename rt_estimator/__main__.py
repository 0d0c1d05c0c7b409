"""``python -m rt_estimator``: the command line (what child processes are started with)."""

import sys

from .cli.main import main

sys.exit(main())
