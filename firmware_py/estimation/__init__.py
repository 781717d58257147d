"""State estimation: attitude filter and per-axis position filters fed by the SensorFrame.

See :mod:`firmware_py.estimation.estimator` for the design and docs/sensors-estimation.md
for what was measured.
"""

from firmware_py.estimation.estimator import Estimator, from_truth
from firmware_py.estimation.state import EstimatorState

__all__ = ["Estimator", "EstimatorState", "from_truth"]
