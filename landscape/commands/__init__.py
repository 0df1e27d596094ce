"""One module per ``landscape`` subcommand: its arguments (``add_*``) and its handler (``run_*``)."""
