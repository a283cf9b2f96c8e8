"""Subcommands of the `sgalign` CLI, one module each."""
