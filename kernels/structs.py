"""Filling the @wp.struct argument groups of the launch wrappers by field name."""


def fill(struct, **values):
    """An instance of the @wp.struct `struct` with every field set from `values`, by name.

    Every field must be given, and nothing else: an argument group is filled by name once,
    so that a wrong array of the same dtype (which a positional launch list accepts
    silently) cannot take another's place.
    """
    fields = set(struct.vars)
    if set(values) != fields:
        missing, extra = sorted(fields - set(values)), sorted(set(values) - fields)
        raise TypeError(f"{struct.key}: missing fields {missing}, unknown {extra}")
    s = struct()
    for name, value in values.items():
        setattr(s, name, value)
    return s
