"""Reference implementation of "High-Quality Face Capture Using Anatomical Muscles".

Bao, Cong, Grabli, Fedkiw, CVPR 2019.  One module per equation group; see README.md for the map.
Units: centimetres for lengths (as the ICT face model), radians for angles.
"""

__version__ = "0.2.0"  # the package's one statement of its version (pyproject reads it)


def log_progress(level: int = 20, stream=None):
    """Show the package's progress lines (the ``logging`` records of ``reference.*``: builders,
    fits, experiments; Newton's residuals at ``logging.DEBUG``) on ``stream`` (default stdout),
    one line each.  Calling it again replaces the handler it installed; returns the handler."""
    import logging
    import sys

    logger = logging.getLogger("reference")
    for h in list(logger.handlers):
        if getattr(h, "_reference_progress", False):
            logger.removeHandler(h)
    class Indented(logging.Formatter):  # the command line's own steps flush left, the rest indented
        def format(self, record):
            message = record.getMessage()
            return message if record.name == "reference.__main__" else "    " + message

    class Lines(logging.Handler):  # writes to the stdout of the moment (notebooks, captured tests)
        def emit(self, record):
            print(self.format(record), file=stream or sys.stdout, flush=True)

    handler = Lines()
    handler.setFormatter(Indented())
    handler._reference_progress = True
    logger.addHandler(handler)
    logger.setLevel(level)
    return handler
