"""Number types with their valid ranges, declared once for msgspec.

The config's sections (`experiments.run.config`), the robot's options
(`agents.controller.Variant`) and the world's setup reply (`agents.setup`) declare their
fields with these; `msgspec.convert` checks a value against its field's range when it
reads a table or a message, and a config error's "expected ..." is written from it.
"""

from __future__ import annotations

import sys
from typing import Annotated, Final

from msgspec import Meta

__all__ = [
    "FLOAT_MAX",
    "BelowHalf",
    "BelowOne",
    "Count",
    "Fraction",
    "InsideHalf",
    "NonNegativeFloat",
    "NonNegativeInt",
    "PositiveFloat",
    "Probability",
]

FLOAT_MAX: Final = sys.float_info.max  # the bound that refuses inf (nan fails every bound)

PositiveFloat = Annotated[float, Meta(gt=0, le=FLOAT_MAX)]
NonNegativeFloat = Annotated[float, Meta(ge=0, le=FLOAT_MAX)]
Probability = Annotated[float, Meta(ge=0, le=1)]
Fraction = Annotated[float, Meta(gt=0, le=1)]  # a gain or a weight: in (0, 1]
BelowOne = Annotated[float, Meta(ge=0, lt=1)]
BelowHalf = Annotated[float, Meta(ge=0, lt=0.5)]
InsideHalf = Annotated[float, Meta(gt=0, lt=0.5)]
Count = Annotated[int, Meta(ge=1)]
NonNegativeInt = Annotated[int, Meta(ge=0)]
