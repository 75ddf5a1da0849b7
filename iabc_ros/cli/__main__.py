"""``python -m iabc_ros.cli`` = the ``iabc`` command."""

import sys

from .parser import main

sys.exit(main())
