"""``python -m app.cli``: the ``wayfinder`` command."""

import sys

from app.cli import main

sys.exit(main())
