"""``python -m xsection_toolkit``: the ``xsection`` command."""

import sys

from xsection_toolkit.cli import main

sys.exit(main())
