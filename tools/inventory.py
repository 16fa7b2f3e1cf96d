"""`python tools/inventory.py ARGS` is `arborsplat inventory ARGS` (arborsplat_ti/cli.py; --help lists them)."""
import sys

from arborsplat_ti.cli import main

if __name__ == "__main__":  # spawned worker processes import this file again: run only as a script
    sys.exit(main(["inventory", *sys.argv[1:]]))
