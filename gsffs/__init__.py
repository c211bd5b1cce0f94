"""gsffs: Gaussian Splatting Feature Fields for privacy-preserving visual localization.

Layers (imports run one way, bottom to top):
    geometry  -> SE(3), quaternions, conventions, pose errors, pose files
    data      -> readers returning one ``Scene`` type      (uses geometry)
    render    -> projection + rasterizer on tensors          (uses geometry)
    model     -> Gaussians, triplanes, encoders, prototypes  (uses render, geometry)
    train     -> losses, trainer                             (uses model, data, render)
    localize  -> retrieval, refinement, privacy export, eval (uses model, data, render)
    cli       -> the ``gsffs`` command, imported by nothing
"""

import os as _os
import sys as _sys

__version__ = "0.1.0"

# numba's default "omp" threading layer leaves its worker threads spinning after every parallel
# kernel; on a small CPU they starve the torch ops that follow (measured here: a chain of 30
# elementwise ops on 70k values went from 8 ms to 810 ms after one triplane backward, and a
# joint training step on fox from ~1 s to ~25 s). The "workqueue" layer sleeps between
# kernels. Set before numba is imported (it reads the variable then), or on its config if a
# caller imported numba first; a user's own NUMBA_THREADING_LAYER wins.
if "NUMBA_THREADING_LAYER" not in _os.environ:
    if "numba" in _sys.modules:
        _numba_config = _sys.modules["numba"].config
        if _numba_config.THREADING_LAYER == "default":
            _numba_config.THREADING_LAYER = "workqueue"
    else:
        _os.environ["NUMBA_THREADING_LAYER"] = "workqueue"
