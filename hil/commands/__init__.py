"""``etcs-hil``'s subcommands that have moved into a module of their own (the others are ``hil/*_cmd.py`` for now)."""
