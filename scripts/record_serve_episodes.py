"""Moved to `fasa loadtest-record` (fasa.serve.loadtest.record_command); this wrapper forwards its options there,
so the command that made the committed recording still runs.

    .venv/bin/python scripts/record_serve_episodes.py [OPTIONS]  ==  fasa loadtest-record [OPTIONS]
"""

import sys

from fasa.cli import main

if __name__ == "__main__":
    main(["loadtest-record", *sys.argv[1:]])
