import sys

from whleaper.control.native import main

sys.exit(main())
