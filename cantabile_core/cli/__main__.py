"""`python -m cantabile_core.cli ...`: what launchers of `cantabile train` run."""

import sys

from cantabile_core.cli import main

sys.exit(main())
