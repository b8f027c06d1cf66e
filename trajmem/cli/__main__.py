"""``python -m trajmem.cli``."""

import sys

from . import main

sys.exit(main())
