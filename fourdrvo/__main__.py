import sys

from fourdrvo.cli import main

sys.exit(main())
