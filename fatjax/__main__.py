"""`python -m fatjax ...`: the same as the `fatjax` command."""

from fatjax.cli.main import main

raise SystemExit(main())
