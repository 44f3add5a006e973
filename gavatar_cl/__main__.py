import sys

from gavatar_cl.app.cli import main

sys.exit(main())
