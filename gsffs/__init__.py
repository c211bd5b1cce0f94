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

__version__ = "0.1.0"
