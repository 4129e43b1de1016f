"""``python -m hand.emulator``: a bus of emulated XM430-W350 servos on a pseudo-terminal (see hand.emulator.bus)."""

import sys

from hand.emulator.bus import main

sys.exit(main())
