"""``python -m mvg`` is the ``mvg`` command line."""

import sys

from mvg.cli import main

sys.exit(main())
