import sys

from hexapose.daemon.cli import main

sys.exit(main())
