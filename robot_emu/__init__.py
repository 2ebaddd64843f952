"""robot-emu: the launcher and wiring of the emulated robot (CLI, single-process loop)."""
__version__ = "0.1.0"
