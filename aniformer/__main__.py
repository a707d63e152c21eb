"""``python -m aniformer``: the ``aniformer`` command."""

import sys

from .cli import main

sys.exit(main())
