"""Exceptions of the plant package: one root for everything it raises."""


class PlantError(ValueError):
    """Bad plant input (shape, finiteness, range) or a state that stopped being finite.

    The plant raises before changing anything, or restores the state it had
    before the failing call, so a caught PlantError leaves a usable plant.
    """
