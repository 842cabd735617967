"""orchard-servo: visual servoing of an eye-in-hand camera onto apples (Häni & Isler, IROS 2016)."""

__version__ = "0.1.0"
