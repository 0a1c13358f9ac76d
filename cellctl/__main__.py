"""`python -m cellctl` runs the command line."""

import sys

from cellctl.cli import main

sys.exit(main())
