"""The ``optcar`` subcommands, one module each (``cli.COMMANDS`` names them).

Each module holds its command's ``add_arguments(parser)`` and ``run(args) -> int``, the helpers that
turn flags into the library's arguments, and the printing and plotting that only the command does.
A module imports the library; no library module imports one of these (tests/core/test_layering.py).
"""
