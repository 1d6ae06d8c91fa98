"""The command-line entry points: argparse lives here and nowhere else in the library.

Each module is one command, run as ``python -m jaxrov.cli.NAME``, as the design card's
``python -m jaxrov.ppo`` / ``jaxrov.eval`` (which hand over to these) or as a console script
(``[project.scripts]`` in ``pyproject.toml``). A command parses and checks its flags, builds
the library's configs and calls the library; nothing in the library imports this package.
"""
