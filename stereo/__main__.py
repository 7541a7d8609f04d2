"""``python -m stereo`` runs the command line."""

import sys

from stereo.cli.main import main

sys.exit(main())
