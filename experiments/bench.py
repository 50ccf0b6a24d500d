"""Performance benchmark (issue 6): ``python experiments/bench.py [--quick] [--out DIR]``.

Thin wrapper over :func:`nftorch.bench.main` (also ``nftorch bench``); see docs/performance.md.
"""

import sys

from nftorch.bench import main

if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
