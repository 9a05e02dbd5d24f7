"""Moved to `fasa timing-costs reset` (fasa.bench.costs); this wrapper forwards its options there, so the command
recorded in the committed results still runs.

    .venv/bin/python scripts/reset_cost.py [OPTIONS]  ==  fasa timing-costs reset [OPTIONS]
"""

import sys

from fasa.cli import main

if __name__ == "__main__":
    main(["timing-costs", "reset", *sys.argv[1:]])
