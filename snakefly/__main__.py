import sys

from snakefly.cli import main

sys.exit(main())
