"""Subcommands of `sgdapp`, one module each (see sgdapp.app.cli)."""
