"""``python -m jaxerode``: the ``jaxerode`` command."""

import sys

from ._cli import main

sys.exit(main())
