"""The privacy-preserving localization service: ``gsffs serve`` on Ray Serve.

The server holds private scenes only (geometry, one label per Gaussian per level, the
query-side nets, the mapping cameras; never appearance). A client runs the scene's query-side
nets on its own device (:mod:`gsffs.client`) and sends label maps and intrinsics; the server
refines the pose and answers in the hloc convention.

Modules: :mod:`~gsffs.service.config` (``ServeConfig``), :mod:`~gsffs.service.wire` (the
wire format, shared with the client: no Ray, no web framework), :mod:`~gsffs.service.security`
(tokens, scene ids), :mod:`~gsffs.service.scenes` (the scene folder, refusing full scenes),
:mod:`~gsffs.service.deployments` (the Serve deployments and the HTTP front end),
:mod:`~gsffs.service.server` (start / stop / serve forever) and :mod:`~gsffs.service.fanout`
(a query set localized through the same deployment, the ``--engine ray`` path).

Importing this package imports neither Ray nor FastAPI, so the client can use the wire format
without them.
"""
