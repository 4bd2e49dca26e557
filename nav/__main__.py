import sys

from nav.cli import main

sys.exit(main())
