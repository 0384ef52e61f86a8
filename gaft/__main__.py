import sys

from gaft.cli import main

sys.exit(main())
