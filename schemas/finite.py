"""Refuse non-finite numbers anywhere in a message (JSON cannot carry NaN or infinity)."""

import math

import msgspec


def check_finite(value, path: str = "$") -> None:
    """Raise ValueError naming the first NaN or infinity inside ``value`` (Structs, lists,
    tuples, floats)."""
    kind = type(value)
    if kind is float:
        if not math.isfinite(value):
            raise ValueError(f"non-finite number {value!r} at `{path}`")
    elif kind is list or kind is tuple:
        if value and type(value[0]) is float:
            try:
                if math.isfinite(math.fsum(value)):
                    return
            except (ValueError, OverflowError, TypeError):
                pass
        for i, item in enumerate(value):
            check_finite(item, f"{path}[{i}]")
    elif isinstance(value, msgspec.Struct):
        for name in value.__struct_fields__:
            item = getattr(value, name)
            kind = type(item)
            if kind is float:
                if not math.isfinite(item):
                    raise ValueError(f"non-finite number {item!r} at `{path}.{name}`")
            elif kind is not int and kind is not str and item is not None:
                check_finite(item, f"{path}.{name}")
