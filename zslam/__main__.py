import sys

from zslam.cli import main

sys.exit(main())
