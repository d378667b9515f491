"""mmctl: experiment runner for robust multi-model predictive control via integral sliding modes.

Reproduces Galván-Guerra, Incremona, Fridman, Ferrara, "Robust Multi-Model Predictive Control
via Integral Sliding Modes", IEEE Control Systems Letters, 2022.
"""

import time as _time

__version__ = "0.1.0"
IMPORTED_AT = _time.perf_counter()  # for `mmctl run --profile`
