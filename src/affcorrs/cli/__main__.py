"""``python -m affcorrs.cli``: the same as the ``affcorrs`` command."""

import sys

from .main import main

sys.exit(main())
