"""One module per `rigd` sub-command.

Each module defines ``NAME`` (the sub-command), ``HELP`` (one line), ``add_arguments(parser)``
and ``run(args) -> int`` (the exit status). `rigd.cli` discovers them, so adding a command
means adding a module here and nothing else. Heavy imports belong inside ``run`` so that
``rigd --help`` stays fast and one broken optional dependency never breaks every command.
"""
