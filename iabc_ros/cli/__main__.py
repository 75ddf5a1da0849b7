"""``python -m iabc_ros.cli`` = the ``iabc`` command."""

import sys

from .main import main

sys.exit(main())
