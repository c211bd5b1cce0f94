"""``gsffs view``: a web viewer (viser) of a trained scene and of localization results.

Above model, render, data, geometry and localize; nothing but the CLI imports it.

* ``config``: :class:`ViewerConfig`, what to show;
* ``content``: the inputs loaded, and everything the page shows computed from them without
  a web server (splats, colourings, camera poses, pose errors, renders by the rasterizer);
* ``server``: the viser page itself, :func:`start_viewer` -> :class:`ViewerHandle`;
* ``browser``: headless Chromium over the DevTools protocol, for screenshots and tests.

viser (``pip install 'gsffs[viewer]'``) is imported only when a viewer starts.
"""

from gsffs.viewer.config import ViewerConfig
from gsffs.viewer.content import ViewerContent
from gsffs.viewer.server import Sent, ViewerHandle, start_viewer

__all__ = ["Sent", "ViewerConfig", "ViewerContent", "ViewerHandle", "start_viewer"]
