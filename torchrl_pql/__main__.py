"""``python -m torchrl_pql``: the ``torchrl-pql`` command."""
import sys

from torchrl_pql.cli import main

sys.exit(main())
