"""Performance benchmark: ``python experiments/bench.py [--quick] [--out DIR]`` (see docs/performance.md).

:func:`nftorch.bench.main` (also ``nftorch bench``) with the frozen implementations of
``tests/reference.py``, loaded by path, so that the report includes the comparisons against them.
"""

import sys
from pathlib import Path

from nftorch.bench import load_reference, main

REFERENCE = Path(__file__).resolve().parents[1] / "tests" / "reference.py"

if __name__ == "__main__":
    sys.exit(main(sys.argv[1:], reference=load_reference(str(REFERENCE))))
