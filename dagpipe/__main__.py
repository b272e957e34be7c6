import sys

from dagpipe.cli import main

sys.exit(main())
