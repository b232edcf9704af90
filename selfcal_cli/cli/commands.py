"""The list of subcommands, one module each."""

COMMANDS = []
