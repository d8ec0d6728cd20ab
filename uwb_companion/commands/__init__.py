"""CLI subcommands: each module exposes ``add_arguments(parser)`` and ``run(args) -> int``.

They are the shell: they may print, use asyncio and open files. ``cli.py`` imports them lazily,
sets up logging and turns their return value (and ``ConfigError``) into the exit code.
"""
