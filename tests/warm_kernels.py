"""Fill Numba's cache with the kernels the tests' spawned services use, once, before the suite.

On a clean checkout every kernel compiles on first use. Under ``make test`` two workers
then start estimators, twins and controllers at once, each compiling the same kernels
for a minute or more on a slow machine, and a test waiting for its first estimate waits
for that compile instead. Compiled once here, serially, they load in a second.
``make test`` runs this before pytest: ``python -m tests.warm_kernels``.
"""

from __future__ import annotations

import time
from pathlib import Path

from rt_estimator.core.model import load_model
from rt_estimator.estimation.estimator import Estimator, EstimatorConfig
from rt_estimator.plant.control import MPC, ControlConfig
from rt_estimator.rig import kernels as rig_kernels
from rt_estimator.services.twin_live import warm_up

RECORDINGS = Path(__file__).resolve().parents[1] / "recordings"


def main() -> None:
    start = time.perf_counter()
    warm_up()
    rig_kernels.warm()
    for path in sorted(RECORDINGS.glob("*.npz")):
        model = load_model(path)
        Estimator(model, EstimatorConfig()).warm()
        if model.horizons[0] == 1:  # the predictive controller's planner feeds back 1 frame
            MPC.planner_for(model, ControlConfig()).warm()
    print(f"kernels compiled or loaded in {time.perf_counter() - start:.1f} s")


if __name__ == "__main__":
    main()
