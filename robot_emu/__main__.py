import sys

from robot_emu.cli import main

sys.exit(main())
