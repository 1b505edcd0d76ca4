"""`python -m bridge.cli`: the `accelbridge` command without its entry-point script."""

import sys

from . import main

sys.exit(main())
