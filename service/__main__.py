"""`python -m service --artifacts DIR --store DIR`: the same as `vxp serve`, without the training package."""

import sys

from service.cli import main

sys.exit(main())
