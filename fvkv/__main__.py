"""``python -m fvkv`` runs the command line."""

import sys

from fvkv.cli import main

sys.exit(main())
