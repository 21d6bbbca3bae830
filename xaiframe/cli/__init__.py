"""The ``xaiframe`` command line: one module per command or command family.

:mod:`.main` is the entry point (``xaiframe = "xaiframe.cli:main"``) and
:mod:`.parser` builds the argparse tree; the checks of command-line text and
their error type, which plugins' commands use too, are in the core
(:mod:`xaiframe.core.argtypes`, :mod:`xaiframe.core.errors`). Each command's
module parses nothing itself and imports its mode's machinery only when the
command runs, so ``xaiframe --help`` stays fast.

May import: everything in xaiframe (it is the top layer); no plugin by name.
"""
from xaiframe.cli.common import (
                                 EXIT_INTERNAL,
                                 EXIT_OK,
                                 EXIT_PLUGIN_FAILED,
                                 EXIT_USAGE,
                                 check_not_in_package,
                                 positive_int,
)
from xaiframe.cli.main import main
from xaiframe.cli.parser import build_parser

__all__ = ["main", "build_parser", "EXIT_OK", "EXIT_INTERNAL", "EXIT_USAGE", "EXIT_PLUGIN_FAILED",
           "check_not_in_package", "positive_int"]
