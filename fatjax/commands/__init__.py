"""Subcommands of the `fatjax` command line (one module each)."""
