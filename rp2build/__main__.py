import sys

from rp2build.cli import main

sys.exit(main())
