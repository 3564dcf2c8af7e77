"""The HTTP service and the browser UI (``affcorrs serve``): :mod:`~affcorrs.serve.app` (the
FastAPI app: Host, token and body-reader middlewares, the routes), :mod:`~affcorrs.serve.schemas`
(request and response bodies), :mod:`~affcorrs.serve.codec` (base64 images, masks, depth),
:mod:`~affcorrs.serve.limits` (the load-shedding settings), :mod:`~affcorrs.serve.work` (the
bounded queue for model work), :mod:`~affcorrs.serve.server` (uvicorn's limits and a deadline
for request heads), :mod:`~affcorrs.serve.public` (names instead of server paths in answers) and
``static/`` (the page, in plain JavaScript: nothing loads from a CDN)."""
