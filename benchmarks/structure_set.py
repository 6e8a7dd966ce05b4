"""Structure-set reconstruction cost and accuracy: ``warp_organs.studies.structure_sets`` (the
harness lives in the package so that its test imports it; each case runs in a child process).
Usage: see that module's docstring, e.g.

    python3 benchmarks/structure_set.py --one-core SOURCE [--label ...] [--check]
    bash benchmarks/structure_set_table.sh      # every row of the README table
"""

import sys

from warp_organs.studies.structure_sets import main

if __name__ == "__main__":
    sys.exit(main())
