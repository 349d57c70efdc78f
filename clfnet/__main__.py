import sys

from clfnet.cli import main

sys.exit(main())
