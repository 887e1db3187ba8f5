import sys

from bayesgrasp.cli import main

sys.exit(main())
