"""Moved to `fasa timing-costs render` (fasa.bench.costs); this wrapper forwards its options there, so the command
recorded in the committed results still runs.

    .venv/bin/python scripts/render_cost.py [OPTIONS]  ==  fasa timing-costs render [OPTIONS]
"""

import sys

from fasa.cli import main

if __name__ == "__main__":
    main(["timing-costs", "render", *sys.argv[1:]])
