import sys

from quadlib.cli import main

sys.exit(main())
