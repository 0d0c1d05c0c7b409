"""``python -m rt_estimator``: the command line (what child processes are started with)."""

import sys

from .cli.main import main

if __name__ == "__main__":  # processes spawned from this one (Dask's workers) import it too
    sys.exit(main())
