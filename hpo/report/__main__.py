"""``python -m hpo.report``: :func:`hpo.report.cli.main`."""

import sys

from hpo.report.cli import main

sys.exit(main())
