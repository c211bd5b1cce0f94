"""gsffs: Gaussian Splatting Feature Fields for privacy-preserving visual localization.

Layers (imports run one way, bottom to top):
    geometry  -> SE(3), quaternions, conventions, pose errors, pose files
    data      -> readers returning one ``Scene`` type        (uses geometry)
    render    -> projection + rasterizer on tensors            (uses geometry)
    model     -> Gaussians, triplanes, encoders, prototypes,
                 the scene files (full and private)            (uses render, geometry)
    train     -> losses, densification schedule, the loop      (uses model, data, render)
    localize  -> retrieval, refinement, evaluation             (uses model, data, render)
    audit     -> the privacy audit                             (uses train, model, data)
    demo      -> the embedded-scene demo                       (uses train, localize)
    cli       -> the ``gsffs`` command, imported by nothing
Beside them, used by every layer: ``errors``, ``atomic`` (atomic writes), ``checkpoint``
(safetensors + JSON model files), ``configs`` (typed configs and their profiles), ``threads``.
The method, its open points and this project's deviations: docs/method.md.
"""

import os as _os
import sys as _sys

__version__ = "0.1.0"

# numba's default "omp" threading layer leaves its worker threads spinning after every parallel
# kernel, which starves the torch ops that follow on a small CPU (docs/method.md §5); the
# "workqueue" layer sleeps between kernels. Set before numba is imported (it reads the
# variable then), or on its config if a caller imported numba first; a user's own
# NUMBA_THREADING_LAYER wins.
if "NUMBA_THREADING_LAYER" not in _os.environ:
    if "numba" in _sys.modules:
        _numba_config = _sys.modules["numba"].config
        if _numba_config.THREADING_LAYER == "default":
            _numba_config.THREADING_LAYER = "workqueue"
    else:
        _os.environ["NUMBA_THREADING_LAYER"] = "workqueue"
