"""``python -m fasa``: the same command line as ``fasa`` (what `fasa sweep` runs each step with)."""

from fasa.cli import main

main()
