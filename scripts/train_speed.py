"""Moved to `fasa timing-costs train-speed` (fasa.bench.costs); this wrapper forwards its options there, so the command
recorded in the committed results still runs.

    .venv/bin/python scripts/train_speed.py [OPTIONS]  ==  fasa timing-costs train-speed [OPTIONS]
"""

import sys

from fasa.cli import main

if __name__ == "__main__":
    main(["timing-costs", "train-speed", *sys.argv[1:]])
