"""Layer 7, the `fatjax` command line: the dispatcher (main) and one module per subcommand."""
