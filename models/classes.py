"""The two classes of a range, spelled once: the label value in files (``nlos`` 0/1), the key in model files and
figures ("los"/"nlos"), and the name people read ("LoS"/"NLoS")."""

from __future__ import annotations

from enum import IntEnum


class RangeClass(IntEnum):
    LOS = 0
    NLOS = 1

    @property
    def key(self) -> str:
        """The key in model files and figures: "los" or "nlos"."""
        return self.name.lower()

    @property
    def label(self) -> str:
        """The name people read: "LoS" or "NLoS"."""
        return "LoS" if self is RangeClass.LOS else "NLoS"


LOS, NLOS = RangeClass.LOS, RangeClass.NLOS
CLASSES: tuple[RangeClass, ...] = (LOS, NLOS)
CLASS_KEYS: tuple[str, ...] = tuple(c.key for c in CLASSES)
# the regressor of each class
REGRESSOR_OF: dict[RangeClass, str] = {LOS: "lbcann", NLOS: "nbcann"}
