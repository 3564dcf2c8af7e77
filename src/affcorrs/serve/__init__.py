"""The HTTP service and the browser UI (``affcorrs serve``): :mod:`~affcorrs.serve.app` (the
FastAPI app: Host, token and body-limit middlewares, the routes), :mod:`~affcorrs.serve.schemas`
(request and response bodies), :mod:`~affcorrs.serve.codec` (base64 images, masks, depth) and
``static/`` (the page, in plain JavaScript: nothing loads from a CDN)."""
