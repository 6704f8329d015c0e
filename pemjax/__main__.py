import sys

from pemjax.cli import main

sys.exit(main())
