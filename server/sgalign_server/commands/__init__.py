"""Subcommands of the `sgalign-server` CLI, one module each."""
