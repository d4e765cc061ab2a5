"""Accelerated-time soak of the daemon: the command line of claddaemon.soak (see its docstring).

    python benchmarks/soak.py --sessions N --hours H --seed S [--jobs J] [--zenoh-every K] [--keep DIR]
                              [--controllers pid,lqg,ilqg]
    python benchmarks/soak.py --check RECORD.db      # the record checks alone, on an existing record
"""

import sys

from claddaemon.soak import main

if __name__ == "__main__":
    sys.exit(main())
