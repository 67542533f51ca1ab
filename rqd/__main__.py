"""``python -m rqd`` runs the command line."""

import sys

from rqd.cli import main

sys.exit(main())
