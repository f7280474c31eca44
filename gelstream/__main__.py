import sys

from gelstream.cli import main

sys.exit(main())
