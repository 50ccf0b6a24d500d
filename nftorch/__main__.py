"""``python -m nftorch``: the command line (see :mod:`nftorch.cli`)."""
import sys
from nftorch.cli import main
if __name__ == "__main__":
    sys.exit(main())
