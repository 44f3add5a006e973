import sys

from gavatar_cl.cli import main

sys.exit(main())
