"""The HTTP service and the browser UI (``affcorrs serve``)."""
