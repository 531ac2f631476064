"""Typed, bounded settings with pydantic v2: the field types every settings class uses, and pydantic's
ValidationError turned into the project's one-line-per-error UserError.

Settings classes are `pydantic.dataclasses.dataclass`es: still dataclasses (fields, asdict, the attribute API),
validated when built. Their fields use the strict types below: a string where a number belongs is refused, not
coerced. (Strictness is per field, not per class: a strict class would refuse a section given as a mapping.)
"""
from __future__ import annotations

import math
import re
from typing import Annotated, Union

from pydantic import AfterValidator, Field, PlainValidator, Strict, ValidationError
from pydantic_core import PydanticCustomError

from omp_bench.core.errors import UserError


def _real(value):
    """An int or a float, kept as given (so a config written `lambda_da: 0` hashes as it always did); finite."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise PydanticCustomError("float_type", "must be a number")
    if not math.isfinite(value):
        raise PydanticCustomError("finite_number", "must be a finite number")
    return value


Real = Annotated[Union[int, float], PlainValidator(_real)]
Positive = Annotated[Real, Field(gt=0)]
NonNegative = Annotated[Real, Field(ge=0)]
Probability = Annotated[Real, Field(ge=0, le=1)]
Count = Annotated[int, Strict(), Field(ge=1)]


def _count_or_auto(value):
    if value == "auto" or (isinstance(value, int) and not isinstance(value, bool) and value >= 1):
        return value
    raise PydanticCustomError("count_or_auto", "allowed: a whole number >= 1, or auto")


CountOrAuto = Annotated[Union[int, str], PlainValidator(_count_or_auto)]  # e.g. eval.workers
NonNegativeInt = Annotated[int, Strict(), Field(ge=0)]
Flag = Annotated[bool, Strict()]
Text = Annotated[str, Strict()]

# what is allowed, in the words of the one-line error, per pydantic error type
_ALLOWED = {
    "greater_than": lambda c: f"must be > {c['gt']}",
    "greater_than_equal": lambda c: f"must be >= {c['ge']}",
    "less_than": lambda c: f"must be < {c['lt']}",
    "less_than_equal": lambda c: f"must be <= {c['le']}",
    "literal_error": lambda c: f"allowed: {c['expected']}",
    "int_type": lambda c: "must be an integer",
    "bool_type": lambda c: "must be true or false",
    "string_type": lambda c: "must be a string",
    "list_type": lambda c: "must be a list",
    "dict_type": lambda c: "must be a mapping",
    "too_short": lambda c: f"must have at least {c['min_length']} items",
    "too_long": lambda c: f"must have at most {c['max_length']} items",
}


def choice(pattern: str, allowed: str):
    """A string matching `pattern`, refused as `allowed: <allowed>` (a regex is no help in an error)."""
    compiled = re.compile(pattern)

    def check(value: str) -> str:
        if not compiled.fullmatch(value):
            raise PydanticCustomError("choice", "allowed: {allowed}", {"allowed": allowed})
        return value

    return Annotated[Text, AfterValidator(check)]


def _phrase(error: dict) -> str:
    make = _ALLOWED.get(error["type"])
    if make is not None:
        try:
            return make(error.get("ctx") or {})
        except KeyError:
            pass
    return error["msg"].removeprefix("Value error, ")


def as_user_error(exc: ValidationError, prefix: str = "") -> UserError:
    """One line per error: `train.batch_size=0: must be >= 1`; a cross-field rule's own sentence."""
    lines = []
    for error in exc.errors():
        key = prefix + ".".join(str(p) for p in error["loc"])
        if error["type"] == "value_error":  # a cross-field rule: its sentence names the keys and values
            lines.append(_phrase(error))
        else:
            shown = repr(error["input"])
            lines.append(f"{key}={shown if len(shown) <= 80 else shown[:77] + '...'}: {_phrase(error)}")
    return UserError("\n".join(dict.fromkeys(lines)))


def build(cls, values: dict, prefix: str = ""):
    """cls(**values), with pydantic's errors as the project's UserError."""
    try:
        return cls(**values)
    except ValidationError as exc:
        raise as_user_error(exc, prefix) from None
