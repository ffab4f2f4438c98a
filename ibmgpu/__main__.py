"""``python -m ibmgpu`` = the ``ibmgpu`` command."""

import sys

from .cli import main

sys.exit(main())
