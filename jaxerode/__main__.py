"""``python -m jaxerode``: the ``jaxerode`` command."""

import sys

from .cli import main

sys.exit(main())
