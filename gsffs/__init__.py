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

# torch's OpenMP threads (GNU libgomp in the pip wheels) spin about 300k iterations at every
# barrier before they sleep. When another process takes a core, every small torch op then
# waits, spinning, for its descheduled thread: beside one busy process the quick demo's joint
# step ran 3-8x slower. A spin of 3000 bounds that to about 1.7x for a few per cent alone
# (docs/method.md §5, benchmarks/results/contention_spincount.md). libgomp reads the variable when
# torch loads it, so this works only if gsffs is imported before torch; a user's own
# GOMP_SPINCOUNT or OMP_WAIT_POLICY wins.
if (
    "GOMP_SPINCOUNT" not in _os.environ
    and "OMP_WAIT_POLICY" not in _os.environ
    and "torch" not in _sys.modules
):
    _os.environ["GOMP_SPINCOUNT"] = "3000"
