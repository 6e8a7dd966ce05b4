"""GPU (and CPU) step throughput of the engine: ``warp_organs.studies.throughput`` (the harness
lives in the package so that its test imports it). Usage: see that module's docstring, e.g.

    python3 benchmarks/gpu_throughput.py --device cuda --markdown gpu.md --out gpu.json
    python3 benchmarks/gpu_throughput.py --device cpu --quick
"""

import sys

from warp_organs.studies.throughput import main

if __name__ == "__main__":
    sys.exit(main())
