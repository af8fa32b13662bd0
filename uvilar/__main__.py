"""``python -m uvilar …`` runs the ``uvilar`` command."""

import sys

from cli.main import main

sys.exit(main())
