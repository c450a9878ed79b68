"""The `spread` commands: one module per sub-command, each ``add_arguments(parser)`` and ``run(args)``.

The top floor of the house: a command may import any engine package; no engine package imports a
command. What two commands share belongs to the engine module it is about.
"""
