"""``python -m sb3_incrl`` is the ``sb3-incrl`` command line."""

import sys

from sb3_incrl.cli import main

sys.exit(main())
