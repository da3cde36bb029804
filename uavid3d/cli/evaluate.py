"""Commands: calibrate, evaluate. (Transitional: the parsers still live in the library modules.)"""


def register(sub) -> None:
    from .. import calibrate, evaluate

    calibrate.register(sub)
    evaluate.register(sub)
