"""`python tools/compare.py RUN_A RUN_B [--metric M]` is `arborsplat compare ...` (arborsplat_ti/cli.py)."""
import sys

from arborsplat_ti.cli import main

if __name__ == "__main__":
    sys.exit(main(["compare", *sys.argv[1:]]))
