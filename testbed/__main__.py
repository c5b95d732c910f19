"""``python3 -m testbed demo|test``: the README's two commands (``testbed.bootstrap``)."""

import sys

from testbed.bootstrap import main

sys.exit(main())
