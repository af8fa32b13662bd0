"""``python -m uvilar …`` runs the ``uvilar`` command (``uvilar.cli.main``: the repository's ``cli/``
folder, installed inside the package)."""

import importlib
import sys

sys.exit(importlib.import_module("uvilar.cli.main").main())
