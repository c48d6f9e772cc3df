"""``python -m rtalloc``: the same as the ``rtalloc`` command."""

import sys

from rtalloc.cli import main

sys.exit(main())
