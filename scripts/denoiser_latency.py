"""Moved to `fasa timing-costs denoiser-latency` (fasa.bench.denoiser_latency); this wrapper forwards its options
there, so the command that made the committed results still runs. Unlike the old script, it writes its JSON
by default (results/classes/denoiser_latency.json; --out to put it elsewhere).

    .venv/bin/python scripts/denoiser_latency.py [OPTIONS]  ==  fasa timing-costs denoiser-latency [OPTIONS]
"""

import sys

from fasa.cli import main

if __name__ == "__main__":
    main(["timing-costs", "denoiser-latency", *sys.argv[1:]])
