"""Commands: pack, splits. (Transitional: the parsers still live in the library modules.)"""


def register(sub) -> None:
    from ..data import packed, splits

    packed.register(sub)
    splits.register(sub)
