"""``python -m stgs``: the command line (``stgs --help``)."""

import sys

from .cli import main

sys.exit(main())
